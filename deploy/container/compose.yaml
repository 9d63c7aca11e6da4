# bodycap server + zenoh router — UNTESTED: there is no container engine on the dev machines.
# From the repository root:  BODYCAP_ADMIN_TOKEN=... docker compose -f deploy/container/compose.yaml up
# (or podman-compose).  Nodes connect to the router: bodycap node sim --zenoh-connect tcp/HOST:7447
services:
  router:
    # zenohd 1.10.2, the same version as eclipse-zenoh in bodycap (tag not checked here: no
    # registry access on the dev machines; any image running zenohd 1.10.2 will do)
    image: docker.io/eclipse/zenoh:1.10.2
    command: ["--config", "/etc/bodycap/router.json5"]
    volumes:
      - ../zenoh/router.json5:/etc/bodycap/router.json5:ro
    ports:
      - "7447:7447"
    restart: on-failure

  server:
    build:
      context: ../..
      dockerfile: deploy/container/Containerfile
    # arguments added to `bodycap serve`: the server listens on 7447 inside its own container
    # (not published: the router owns 7447 on the host) and connects to the router
    command: ["--zenoh-connect", "tcp/router:7447", "--suits", "*"]
    environment:
      BODYCAP_ADMIN_TOKEN: ${BODYCAP_ADMIN_TOKEN:?set BODYCAP_ADMIN_TOKEN}
      BODYCAP_READ_TOKEN: ${BODYCAP_READ_TOKEN:-}
    volumes:
      - sessions:/var/lib/bodycap/sessions
    ports:
      - "8000:8000"
    depends_on:
      - router
    restart: on-failure

volumes:
  sessions:
