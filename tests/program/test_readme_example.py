"""The README's "Wiring your own controller" example really flies with the guard (lockstep)."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
from pathlib import Path

from guard.log.audit import audit_log
from guard.log.flight import read_flight

README = Path(__file__).parents[2] / "README.md"


def _port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_readme_wiring_example_flies(tmp_path: Path) -> None:
    code = re.search(r"## Wiring your own controller.*?```python\n(.*?)```", README.read_text(), re.S)
    assert code is not None
    zport = _port(socket.SOCK_STREAM)
    keys = tmp_path / "keys"
    from guard.trust.keys import init_keys

    init_keys(keys)
    script = code.group(1).replace("tls/127.0.0.1:7447", f"tls/127.0.0.1:{zport}")
    script = script.replace('KEYS = "keys"', f"KEYS = {str(keys)!r}")
    script = script.replace("while True:\n    time.sleep(1)", "time.sleep(60)")
    assert f"tls/127.0.0.1:{zport}" in script and str(keys) in script
    (tmp_path / "controller.py").write_text(script)
    comp, gcs, bind = (_port(socket.SOCK_DGRAM) for _ in range(3))
    cli = [sys.executable, "-m", "sim"]
    sim = subprocess.Popen([*cli, "sim", "--lockstep", "--companion", f"127.0.0.1:{comp}", "--gcs",
                            f"127.0.0.1:{gcs}", "--bind", f"127.0.0.1:{bind}", "--initial-set", "secret",
                            "--seed", "4", "--keys", str(keys), "-q"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctl = subprocess.Popen([sys.executable, str(tmp_path / "controller.py")],
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    log = tmp_path / "g.mcap"
    try:
        r = subprocess.run([*cli, "guard", "--vehicle", f"udpin:127.0.0.1:{comp}", "--zenoh-listen",
                            f"tls/127.0.0.1:{zport}", "--lockstep", "--arm", "--max-steps", "200", "--keys", str(keys),
                            "--wait-ai", "20", "--log", str(log)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
    finally:
        for p in (ctl, sim):
            p.terminate()
            p.wait(10)
    flight = read_flight([log])
    a = audit_log(flight)
    assert a["safe"] and a["witness_ok"]
    assert sum(s.get("ai") == "ok" for s in flight.steps) >= 190  # the example answered the states
