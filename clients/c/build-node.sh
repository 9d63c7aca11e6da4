#!/bin/sh
# Builds bodycap-c-node (docs/nodes.md) into clients/c/build/: zenoh-pico (static, client only
# needs, out of tree) from ZENOH_PICO_DIR or the release tarball ZENOH_PICO_TARBALL, then the
# node.  Called by `make c-node`; exits 3 with what is missing when zenoh-pico or a tool is absent.
set -eu
HERE=$(cd "$(dirname "$0")" && pwd)
BUILD="$HERE/build"
TARBALL=${ZENOH_PICO_TARBALL:-$HERE/../../../shared/vendor/zenoh-pico-1.9.0.tar.gz}
CC=${CC:-cc}
# zenoh lease (ms): a dead link is noticed within one to two leases (zenoh-pico default 10000)
LEASE_MS=${ZENOH_PICO_LEASE_MS:-10000}
missing() { echo "c-node: $*" >&2; exit 3; }
command -v cmake >/dev/null 2>&1 || missing "cmake not found (apt-get install cmake): needed to build zenoh-pico"
command -v "$CC" >/dev/null 2>&1 || missing "C compiler '$CC' not found"
mkdir -p "$BUILD"
if [ -n "${ZENOH_PICO_DIR:-}" ]; then
  SRC=$(cd "$ZENOH_PICO_DIR" 2>/dev/null && pwd) || missing "ZENOH_PICO_DIR=$ZENOH_PICO_DIR does not exist"
  [ -f "$SRC/CMakeLists.txt" ] && [ -d "$SRC/include/zenoh-pico" ] \
    || missing "ZENOH_PICO_DIR=$SRC is not a zenoh-pico source tree (no CMakeLists.txt / include/zenoh-pico)"
elif [ -f "$TARBALL" ]; then
  SRC="$BUILD/zenoh-pico-1.9.0"
  if [ ! -f "$SRC/CMakeLists.txt" ]; then
    tar -xzf "$TARBALL" -C "$BUILD" || missing "cannot unpack $TARBALL"
  fi
else
  missing "zenoh-pico not found: set ZENOH_PICO_DIR to a zenoh-pico 1.9.0 source tree, or place the release \
tarball zenoh-pico-1.9.0.tar.gz at $TARBALL (upstream: github.com/eclipse-zenoh/zenoh-pico, tag 1.9.0)"
fi
ZB="$BUILD/zenoh-pico"
mkdir -p "$ZB"
if [ ! -f "$ZB/lib/libzenohpico.a" ] || [ "$(cat "$ZB/.source" 2>/dev/null)" != "$SRC lease $LEASE_MS" ]; then
  (cd "$ZB" && cmake -DBUILD_SHARED_LIBS=OFF -DBUILD_EXAMPLES=OFF -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
      -DZ_FEATURE_AUTO_RECONNECT=0 -DZ_TRANSPORT_LEASE=$LEASE_MS "$SRC" >cmake.log 2>&1 && make -j2 zenohpico_static >make.log 2>&1) \
    || { tail -20 "$ZB/cmake.log" "$ZB/make.log" >&2 2>/dev/null; missing "the zenoh-pico build failed (logs in $ZB)"; }
  echo "$SRC lease $LEASE_MS" > "$ZB/.source"
fi
STRICT="-std=c99 -Wall -Wextra -Werror -pedantic -O2"
for f in bodycap_wire bodycap_node bodycap_sim; do
  $CC $STRICT -c "$HERE/$f.c" -o "$BUILD/$f.o"
done
ZDEFS="-DZENOH_LINUX -DZENOH_COMPILER_GCC -DZENOH_C_STANDARD=11 -DZ_BUILD_LOG=0"
$CC -std=gnu11 -Wall -Wextra -Werror -O2 -c "$HERE/linux/line_source.c" -o "$BUILD/line_source.o"
$CC -std=gnu11 -Wall -Wextra -Werror -O2 $ZDEFS -I"$SRC/include" -c "$HERE/linux/bodycap_c_node.c" -o "$BUILD/main.o"
$CC -o "$BUILD/bodycap-c-node" "$BUILD/main.o" "$BUILD/line_source.o" "$BUILD/bodycap_node.o" \
  "$BUILD/bodycap_sim.o" "$BUILD/bodycap_wire.o" "$ZB/lib/libzenohpico.a" -lpthread -lm
echo "c-node: built $BUILD/bodycap-c-node (zenoh-pico from $SRC)"
