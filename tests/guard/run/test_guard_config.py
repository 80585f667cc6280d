"""GuardConfig: defaults, TOML file, flags win, one-line ConfigError on every bad value."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from certificates.errors import ConfigError
from guard.run.cli import configure
from guard.run.config import DEFAULT_LISTEN, GuardConfig, load_config


def parse(argv: list[str]) -> dict[str, object]:
    parser = argparse.ArgumentParser()
    configure(parser)
    return vars(parser.parse_args(argv))


def test_defaults_match_the_contract() -> None:
    cfg = load_config(parse(["--insecure"]))
    assert cfg == GuardConfig(insecure=True)
    assert cfg.vehicle == "udpin:0.0.0.0:14540"
    assert cfg.certificate == "quadrotor_2d"
    assert cfg.vehicle_id == "uav1" and cfg.namespace == "safesec/uav1"
    assert cfg.zenoh_listen == (DEFAULT_LISTEN,) == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh_connect == ()
    assert not cfg.arm and not cfg.lockstep and cfg.log is None and cfg.signing_key is None


def test_flags_parse_into_the_config() -> None:
    cfg = load_config(parse([
        "--vehicle", "udpin:127.0.0.1:15000", "--vehicle-id", "uav7", "--arm", "--lockstep",
        "--log", "f.mcap", "--max-steps", "12", "--deadline-fraction", "0.3",
        "--disturbance-bound", "0.001,0.002,0.001,0.002", "--zenoh-listen", "tcp/127.0.0.1:9000",
        "--zenoh-listen", "tcp/127.0.0.1:9001", "--insecure",
    ]))  # fmt: skip
    assert cfg.vehicle == "udpin:127.0.0.1:15000" and cfg.vehicle_id == "uav7"
    assert cfg.arm and cfg.lockstep and cfg.log == "f.mcap" and cfg.max_steps == 12
    assert cfg.deadline_fraction == 0.3
    assert cfg.disturbance_bound == (0.001, 0.002, 0.001, 0.002)
    assert cfg.zenoh_listen == ("tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001")


def test_connect_only_drops_the_default_listen() -> None:
    cfg = load_config(parse(["--zenoh-connect", "tcp/127.0.0.1:9000", "--insecure"]))
    assert cfg.zenoh_listen == () and cfg.zenoh_connect == ("tcp/127.0.0.1:9000",)


def test_toml_file_and_flags_win(tmp_path: Path) -> None:
    f = tmp_path / "guard.toml"
    f.write_text(
        'vehicle-id = "uav3"\nlockstep = true\nstale_steps = 2\n'
        'zenoh-listen = "tcp/127.0.0.1:9100"\ndisturbance-bound = 0.001\ninsecure = true\n'
    )
    cfg = load_config(parse(["--config", str(f)]))
    assert cfg.vehicle_id == "uav3" and cfg.lockstep and cfg.stale_steps == 2
    assert cfg.zenoh_listen == ("tcp/127.0.0.1:9100",)
    assert cfg.disturbance_bound == (0.001,)
    cfg = load_config(parse(["--config", str(f), "--vehicle-id", "uav4", "--stale-steps", "9"]))
    assert cfg.vehicle_id == "uav4" and cfg.stale_steps == 9 and cfg.lockstep


@pytest.mark.parametrize(
    "argv",
    [
        ["--vehicle", "serial-port"],
        ["--vehicle-id", "uav/1"],
        ["--vehicle-id", "*"],
        ["--zenoh-listen", "127.0.0.1:7447"],
        ["--deadline-fraction", "1.0"],
        ["--deadline-fraction", "0"],
        ["--stale-steps", "-1"],
        ["--telemetry-timeout", "nan"],
        ["--heartbeat-timeout", "0"],
        ["--max-steps", "0"],
        ["--seconds", "-3"],
        ["--disturbance-bound", "1,2"],
        ["--disturbance-bound", "-0.1"],
        ["--disturbance-bound", "a"],
        ["--hold-z", "inf"],
        ["--wait-ai", "-1"],
    ],
)
def test_bad_values_are_one_line_config_errors(argv: list[str]) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(parse(argv))
    assert "\n" not in str(err.value) and str(err.value).startswith("config")


@pytest.mark.parametrize(
    "text",
    [
        "vehicle_id = 3\n",  # wrong type
        "arm = 1\n",  # not a bool
        "nonsense = true\n",  # unknown key
        "stale_steps = 1.5\n",
        "this is not toml",
        "zenoh_listen = [1, 2]\n",
    ],
)
def test_bad_toml_is_a_one_line_config_error(tmp_path: Path, text: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config({"config": str(f)})
    assert "\n" not in str(err.value)


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config({"config": str(tmp_path / "nope.toml")})


def test_config_is_frozen_and_json_has_no_key_material() -> None:
    cfg = GuardConfig(signing_key="/secret/key")
    with pytest.raises(AttributeError):
        cfg.vehicle_id = "x"  # type: ignore[misc]
    out = cfg.to_json()
    assert out["signing"] is True and out["zenoh_listen"] == [DEFAULT_LISTEN]
