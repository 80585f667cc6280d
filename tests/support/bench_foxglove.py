"""Cost on the guard's loop of the Foxglove scene (not a test): per ``write`` of a real
``/guard/step`` record (tests/data/guarded_tracker.mcap), (a) McapRecorder without and with the
scene, (b) LiveRecorder (queue hand-off) with a subscribed client, calls 10 ms apart so the
publisher thread runs between them as in a flight. Prints median / p99 / max in us.

    PYTHONPATH=$PWD:$PWD/tests python tests/support/bench_foxglove.py
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from certificates import load_certificate
from guard.log.reader import read_messages
from guard.log.recorder import McapRecorder, NullRecorder
from guard.view.live import LiveRecorder, LiveServer
from guard.view.scene import SceneBuilder
from support.foxglove_ws import FoxgloveClient

DATA = Path(__file__).resolve().parents[1] / "data" / "guarded_tracker.mcap"
N = 600


def _stats(name: str, us: list[float]) -> None:
    us = sorted(us)
    print(f"{name:40s} median {statistics.median(us):7.1f}  p99 {us[int(0.99 * len(us))]:7.1f}  max {us[-1]:7.1f} us")


def _loop(rec: NullRecorder | LiveRecorder, steps: list[dict[str, Any]]) -> tuple[list[float], list[float]]:
    """write() every 10 ms, busy-waiting in between (the hot path holding the GIL): write times and
    how late the loop saw each 10 ms instant (us)."""
    us, late = [], []
    for s in steps:
        due = time.perf_counter() + 0.01
        t0 = time.perf_counter()
        rec.write("/guard/step", s)
        us.append((time.perf_counter() - t0) * 1e6)
        while time.perf_counter() < due:
            pass
        late.append((time.perf_counter() - due) * 1e6)
    return us, late


def main() -> None:
    cert = load_certificate("quadrotor_2d")
    recs = [m for t, _, m in read_messages(DATA) if t == "/guard/step"]
    steps = [{**recs[i % len(recs)], "k": i} for i in range(N)]
    with tempfile.TemporaryDirectory() as tmp:
        for label, scene in (("McapRecorder, no scene", None), ("McapRecorder + scene", SceneBuilder(cert))):
            rec = McapRecorder(str(Path(tmp) / "b.mcap"), "bench", scene=scene)
            rec.write("/guard/config", {"certificate": {}, "sha256": "", "version": "b", "options": {}})
            us = []
            for s in steps:
                t0 = time.perf_counter()
                rec.write("/guard/step", s)
                us.append((time.perf_counter() - t0) * 1e6)
            rec.close()
            _stats(label, us)
    sys.setswitchinterval(0.0005)  # as guard.run.cli.run_guard
    _stats("loop wake-up lateness, no publisher", _loop(NullRecorder(), steps)[1])
    server = LiveServer("127.0.0.1", 0)
    live = LiveRecorder(NullRecorder(), server, cert)
    # the client is another process (as the Foxglove app): it subscribes to everything and reads
    reader = subprocess.Popen([sys.executable, __file__, "--client", str(server.port)], env=os.environ)
    time.sleep(2.0)
    live.write("/guard/config", {"certificate": {}, "sha256": "", "version": "b", "options": {}})
    us, late = _loop(live, steps)
    time.sleep(0.5)
    _stats("LiveRecorder.write (hand-off)", us)
    _stats("loop wake-up lateness with publisher", late)
    print(f"published {live.published}, dropped {live.dropped}, errors {live.errors}, "
          f"step bytes {len(json.dumps(steps[0]))}")
    reader.terminate()
    reader.wait()
    live.close()


def client(port: int) -> None:
    c = FoxgloveClient("127.0.0.1", port)
    while True:
        m = c.next()
        if isinstance(m, dict) and m.get("op") == "advertise":
            c.send_json({"op": "subscribe", "subscriptions": [{"id": ch["id"], "channelId": ch["id"]}
                                                              for ch in m["channels"]]})  # fmt: skip


if __name__ == "__main__":
    if sys.argv[1:2] == ["--client"]:
        client(int(sys.argv[2]))
    else:
        main()
