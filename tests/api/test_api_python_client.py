"""The bodycap-client distribution against a real server: REST helpers, sync and async frame
iteration with acknowledgements, typed frames, errors."""

from __future__ import annotations

import ast
import asyncio
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "clients" / "python"))

from bodycap_client import AsyncClient, BodycapError, Client, Frame  # noqa: E402


def test_client_distribution_imports_nothing_of_the_server():
    root = Path(__file__).resolve().parents[2] / "clients" / "python" / "bodycap_client"
    allowed = {"__future__", "asyncio", "collections", "dataclasses", "json", "time", "urllib", "typing",
               "numpy", "httpx", "websockets", "zenoh", "bodycap_client"}
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert name.split(".")[0] in allowed, f"{path.name} imports {name}"


def test_rest_helpers_return_data_and_raise_actionable_errors(view, serve):
    server = serve(view, admin_token="adm")
    with Client(server.url) as anonymous:
        assert anonymous.health()["status"] == "ok"
        assert anonymous.suits()[0]["suit"] == "s1"
        frame = anonymous.pose("s1")
        assert isinstance(frame, Frame) and frame.orientations.shape == (15, 4)
        assert anonymous.segment("s1", "head")["name"] == "head"
        with pytest.raises(BodycapError) as err:
            anonymous.calibrate("s1", "n-pose")
        assert err.value.status == 401 and "admin token" in err.value.message
        with pytest.raises(BodycapError) as err:
            anonymous.pose("nosuch")
        assert err.value.status == 404 and err.value.error == "unknown_suit"
        assert "bodycap_stream_clients" in anonymous.metrics()
    with Client(server.url, token="adm") as admin:
        assert len(admin.calibrate("s1", "n-pose")["segments"]) == 15
        with pytest.raises(BodycapError) as err:
            admin.calibrate("s1", "t-pose")
        assert err.value.status == 409
        body = admin.set_body("s1", "arm", 1.7)
        assert (body["preset"], body["height_m"], body["measured"]) == ("arm", 1.7, [])


def test_sync_frames_are_typed_in_order_and_selected(view, serve):
    server = serve(view, demo=True)
    with Client(server.url) as client:
        frames = list(client.frames("s1", segments=["pelvis", "head"], limit=50))
    seqs = [f.seq for f in frames]
    assert len(frames) == 50 and seqs == sorted(seqs) and seqs[-1] - seqs[0] < 60
    assert frames[0].names == ["pelvis", "head"]
    q = frames[-1].orientation("head")
    assert q.dtype == np.float64 and abs(np.linalg.norm(q) - 1) < 1e-9
    assert frames[-1].joints["knee_l"].degrees.shape == (3,)


def test_slow_sync_consumer_with_window_1_gets_fresh_frames(view, serve):
    server = serve(view, demo=True)
    pairs = []  # (the view's newest seq when the next frame was asked for, that frame's seq)
    newest = None
    with Client(server.url) as client:
        for frame in client.frames("s1", window=1, limit=8):  # acknowledged when the next is asked for
            if newest is not None:
                pairs.append((newest, frame.seq))
            time.sleep(0.2)  # 5 frames/s of "work": the slowness under test
            newest = view.latest_frame("s1").seq
    # each frame is the newest when asked for (one frame of slack: the view's latest may not have
    # reached the hub yet), never one held back during the work
    assert len(pairs) == 7 and all(seq >= n - 1 for n, seq in pairs), pairs


def test_async_frames_and_helpers(view, serve):
    server = serve(view, demo=True)

    produced: dict[int, float] = {}
    remove = view.add_frame_listener(lambda frame, data: produced.__setitem__(frame.seq, frame.time))

    async def run():
        async with AsyncClient(server.url) as client:
            suits = await client.suits()
            frames = [f async for f in client.frames("s1", rate=50, limit=20)]
            return suits, frames

    try:
        suits, frames = asyncio.run(run())
    finally:
        remove()
    assert suits[0]["suit"] == "s1" and len(frames) == 20
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs))
    # rate=50 on a 100 Hz view: frame times step by at least 20 ms (10 % tolerance); a frame held
    # back by the window may come later, never earlier
    assert all(b.time - a.time >= 0.9 / 50 for a, b in zip(frames, frames[1:])), [f.time for f in frames]
    assert all(s in produced for s in seqs)


def test_stream_refusal_raises_bodycap_error(view, serve):
    server = serve(view, demo=True)
    with Client(server.url) as client:
        with pytest.raises(BodycapError) as err:
            next(iter(client.frames("nosuch")))
    assert err.value.status == 404 and err.value.error == "unknown_suit"
