"""``mocapd check-config`` refuses what ``mocapd run`` would refuse before opening anything: a network endpoint
without ``allow_remote``, or without CURVE unless ``insecure_remote``, and a marker set that does not exist."""

from __future__ import annotations

import pytest

from mocapd.daemon.cli import main as cli


@pytest.mark.parametrize("section", ["publish", "control"])
def test_a_wildcard_endpoint_without_allow_remote_is_refused(tmp_path, capsys, section):
    path = tmp_path / "m.toml"
    path.write_text(f'[{section}]\nendpoint = "tcp://0.0.0.0:5590"\n')
    assert cli.main(["check-config", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"m.toml: {section}.endpoint: tcp://0.0.0.0:5590 is not loopback; set {section}.allow_remote" in err
    path.write_text(f'[{section}]\nendpoint = "tcp://0.0.0.0:5590"\nallow_remote = true\ninsecure_remote = true\n')
    assert cli.main(["check-config", str(path)]) == 0
    assert 'endpoint = "tcp://0.0.0.0:5590"' in capsys.readouterr().out


@pytest.mark.parametrize("section", ["publish", "control"])
def test_a_network_endpoint_without_curve_is_refused_at_load_unless_insecure_remote_says_so(tmp_path, capsys, section):
    from mocapd.daemon.core.config import DaemonConfig, loads
    from mocapd.daemon.core.errors import ConfigError

    path = tmp_path / "lab-3.toml"
    remote = f'[{section}]\nendpoint = "tcp://192.168.7.4:6001"\nallow_remote = true\n'
    path.write_text(remote)
    assert cli.main(["check-config", str(path)]) == 1
    err = capsys.readouterr().err
    assert (
        f"lab-3.toml: {section}: endpoint tcp://192.168.7.4:6001 is not loopback and has no CURVE key: set "
        "curve_secret_key (docs/configuration.md), or insecure_remote = true" in err
    )
    with pytest.raises(ConfigError, match=f"^lab-3: {section}: endpoint tcp://192.168.7.4:6001 is not loopback"):
        loads(DaemonConfig, remote, source="lab-3")
    assert loads(DaemonConfig, remote + "insecure_remote = true\n", source="lab-3")
    assert loads(DaemonConfig, remote + f'curve_secret_key = "{tmp_path}/server.key_secret"\n', source="lab-3")
    for local in ("tcp://127.0.0.2:6001", "ipc:///run/lab-3/pub"):  # loopback needs neither
        assert loads(DaemonConfig, f'[{section}]\nendpoint = "{local}"\nallow_remote = true\n', source="lab-3")


def test_an_unknown_marker_set_is_refused(tmp_path, capsys):
    path = tmp_path / "m.toml"
    path.write_text('[model]\nmarkerset = "no-such-set"\n')
    assert cli.main(["check-config", str(path)]) == 1
    err = capsys.readouterr().err
    assert "m.toml: model.markerset: no marker set 'no-such-set'" in err and "lower-extremity" in err
    path.write_text('[model]\nmarkerset = "bmc-cortex"\n')
    assert cli.main(["check-config", str(path)]) == 0


def test_the_example_config_of_the_unit_passes():
    from pathlib import Path

    example = Path(__file__).parents[2] / "systemd" / "mocapd.toml"
    assert cli.main(["check-config", str(example)]) == 0
