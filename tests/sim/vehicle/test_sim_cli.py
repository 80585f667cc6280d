"""``safesec sim`` flag parsing into a SimConfig, and initial-state draws from the certificate."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from certificates import Certificate, load_certificate
from certificates.errors import ConfigError
from sim.vehicle.cli import build_config, configure, draw_initial_state


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    configure(parser)
    return parser.parse_args(list(argv))


@pytest.fixture(scope="module")
def cert() -> Certificate:
    return load_certificate("quadrotor_2d")


@pytest.mark.parametrize("seed", range(20))
def test_secret_draws_are_in_the_secret_set(cert: Certificate, seed: int) -> None:
    x = np.array(draw_initial_state(cert, "secret", seed))
    assert cert.secret_set.contains(x)


@pytest.mark.parametrize("seed", range(20))
def test_nonsecret_draws_are_off_the_secret_set(cert: Certificate, seed: int) -> None:
    x = np.array(draw_initial_state(cert, "nonsecret", seed))
    assert x[0] < 0 and cert.in_initial_set(x) and not cert.secret_set.contains(x)


def test_draws_are_seeded(cert: Certificate) -> None:
    assert draw_initial_state(cert, "secret", 5) == draw_initial_state(cert, "secret", 5)
    assert draw_initial_state(cert, "secret", 5) != draw_initial_state(cert, "secret", 6)


def test_build_config_defaults_and_flags() -> None:
    cfg = build_config(parse())
    assert cfg.bind == ("127.0.0.1", 14580)
    assert cfg.destinations == (("127.0.0.1", 14540), ("127.0.0.1", 14550))
    assert cfg.period_steps == 10 and not cfg.lockstep and cfg.signing_key is None
    assert cfg.core.com_of_loss_t == 1.0 and cfg.core.initial.x == (0.0, 0.0, 0.0, 0.0)
    assert not cfg.core.dynamics.disturbances.any and not cfg.link_in.active
    cfg = build_config(parse("--lockstep", "--rate", "200", "--initial-state", "0.1,0.2,0.3,0.4",
                             "--com-of-loss-t", "0.5", "--companion", "127.0.0.1:9000",
                             "--wind", "0.1,-0.1", "--loss-out", "0.1"))
    assert cfg.lockstep and cfg.period_steps == 20 and cfg.core.initial.x == (0.1, 0.2, 0.3, 0.4)
    assert cfg.destinations[0] == ("127.0.0.1", 9000) and cfg.link_out.loss == 0.1
    assert cfg.core.dynamics.disturbances.wind_n == 0.1
    cfg = build_config(parse("--initial-set", "secret", "--seed", "3"))
    assert load_certificate("quadrotor_2d").secret_set.contains(np.array(cfg.core.initial.x))


def test_rate_must_divide_dt() -> None:
    with pytest.raises(ConfigError):
        build_config(parse("--rate", "33"))


def test_lockstep_refuses_latency() -> None:
    with pytest.raises(ConfigError):
        build_config(parse("--lockstep", "--latency-out", "0.05"))


def test_a_3_axis_certificate_starts_at_the_reference_altitude_plus_p_d() -> None:
    cfg = build_config(parse("--certificate", "quadrotor_3d", "--initial-state", "0.1,0.2,0.3,0.4,0.25,-0.5",
                             "--reference-altitude", "12"))
    init = cfg.core.initial
    assert init.x == (0.1, 0.2, 0.3, 0.4) and (init.z, init.vz) == (-12.0 + 0.25, -0.5)
    assert cfg.truth_z_ref == -12.0
    cfg = build_config(parse("--certificate", "quadrotor_3d", "--initial-set", "secret", "--seed", "2"))
    cert3 = load_certificate("quadrotor_3d")
    x = np.array([*cfg.core.initial.x, cfg.core.initial.z + 10.0, cfg.core.initial.vz])
    assert cert3.secret_set.contains(x, 1e-12)  # drawn in all six coordinates, default reference 10 m
    assert build_config(parse()).truth_z_ref is None  # planar: the truth stays 4 numbers
    for bad in (["--certificate", "quadrotor_3d", "--initial-state", "0,0,0,0"],
                ["--certificate", "quadrotor_3d", "--altitude", "5"],
                ["--initial-state", "0,0,0,0,0,0"],
                ["--reference-altitude", "10"]):
        with pytest.raises(ConfigError):
            build_config(parse(*bad))
