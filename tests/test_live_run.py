"""``testbed run --live``: the run's topics reach a Foxglove WebSocket client while it goes."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
from pathlib import Path

import pytest

from testbed.cli.main import main
from testbed.logs.reader import read_log

WORLD = Path(__file__).resolve().parents[1] / "worlds" / "speed_bump.toml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_busy_port_is_one_line_before_the_run(tmp_path, capsys) -> None:
    pytest.importorskip("foxglove", reason="live view needs foxglove-sdk (extra 'live')")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = tmp_path / "never.mcap"
        assert main(["run", str(WORLD), "--live", str(port), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("testbed: error: ") and "--live" in err and "\n" not in err
    assert not out.exists()


@pytest.mark.slow
def test_a_live_run_streams_its_topics_from_the_worker_process(tmp_path) -> None:
    pytest.importorskip("foxglove", reason="live view needs foxglove-sdk (extra 'live')")
    ws_client = pytest.importorskip("websockets.sync.client", reason="pip install websockets")
    port = _free_port()
    out = tmp_path / "live.mcap"
    received: dict[str, int] = {}
    wanted = {"/vehicle/state", "/control", "/wheels/contact", "/tf", "/scene"}

    def client() -> None:
        deadline = time.monotonic() + 60.0
        while True:  # the server starts with the worker process
            try:
                ws = ws_client.connect(f"ws://127.0.0.1:{port}",
                                       subprotocols=["foxglove.sdk.v1"], open_timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.05)
        with ws:
            channels: dict[int, str] = {}
            subscribed = False
            while time.monotonic() < deadline and set(received) != wanted:
                try:
                    msg = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                except Exception:  # the server stopped with the run
                    return
                if isinstance(msg, str):
                    op = json.loads(msg)
                    if op["op"] == "advertise":
                        channels.update({c["id"]: c["topic"] for c in op["channels"]})
                    if not subscribed and wanted <= set(channels.values()):
                        subs = [cid for cid, t in channels.items() if t in wanted]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": cid, "channelId": cid} for cid in subs]}))
                        subscribed = True
                elif msg[0] == 0x01:
                    (sub,) = struct.unpack_from("<I", msg, 1)
                    topic = channels[sub]
                    received[topic] = received.get(topic, 0) + 1

    reader = threading.Thread(target=client, daemon=True)
    reader.start()
    # a slow first step would let the client subscribe late: 4 s simulated is plenty
    assert main(["run", str(WORLD), "--live", str(port), "--duration", "4", "--out", str(out),
                 "--json", "--log-points", "off"]) == 0
    reader.join(timeout=30)
    assert set(received) == wanted, received
    assert received["/vehicle/state"] <= read_log(out).counts["/vehicle/state"]
