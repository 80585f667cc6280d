"""A/B of the guard's step latency in real-time flights (sim, guard, tracker on loopback), without
and with ``--foxglove`` and a subscribed client process (not a test):

    PYTHONPATH=$PWD:$PWD/tests python tests/support/bench_foxglove_flight.py
"""

import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from support.foxglove_ws import FoxgloveClient
from support.stack import ENV, Stack, free_port, guard_log


def flight(fox: bool) -> None:
    tmp = Path(tempfile.mkdtemp())
    st = Stack(tmp)
    try:
        st.sim(lockstep=False)
        extra = ["--max-steps", "200"]
        port = free_port(socket.SOCK_STREAM)
        if fox:
            extra += ["--foxglove", f"127.0.0.1:{port}"]
        g = st.guard(*extra, lockstep=False)
        reader = None
        if fox:
            end = time.monotonic() + 30
            while time.monotonic() < end:
                try:
                    FoxgloveClient("127.0.0.1", port).close()
                    break
                except OSError:
                    time.sleep(0.1)
            client = [sys.executable, str(Path(__file__).with_name("bench_foxglove.py")), "--client", str(port)]
            reader = subprocess.Popen(client, env=ENV, stderr=subprocess.DEVNULL)
        st.agent("tracker")
        g.communicate(timeout=120)
        if reader:
            reader.terminate()
            reader.wait()
    finally:
        st.close()
    _, steps, _ = guard_log(st.log)
    def q(key: str) -> str:
        v = sorted(s[key] for s in steps if s.get(key) is not None)
        return f"{key}: n={len(v)} median {statistics.median(v):.0f} p99 {v[int(0.99*len(v))]:.0f} max {v[-1]:.0f}"
    print("foxglove" if fox else "no foxglove", "|", q("latency_ready_us"), "|", q("latency_us"))

if __name__ == "__main__":
    for fox in (False, True, False, True):
        flight(fox)
