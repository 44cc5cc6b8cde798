"""``mocapd check-config`` refuses what ``mocapd run`` would refuse before opening anything: a network endpoint
without ``allow_remote`` and a marker set that does not exist."""

from __future__ import annotations

import pytest

from mocapd.daemon import cli


@pytest.mark.parametrize("section", ["publish", "control"])
def test_a_wildcard_endpoint_without_allow_remote_is_refused(tmp_path, capsys, section):
    path = tmp_path / "m.toml"
    path.write_text(f'[{section}]\nendpoint = "tcp://0.0.0.0:5590"\n')
    assert cli.main(["check-config", str(path)]) == 1
    err = capsys.readouterr().err
    assert f"m.toml: {section}.endpoint: tcp://0.0.0.0:5590 is not loopback; set {section}.allow_remote" in err
    path.write_text(f'[{section}]\nendpoint = "tcp://0.0.0.0:5590"\nallow_remote = true\n')
    assert cli.main(["check-config", str(path)]) == 0
    assert 'endpoint = "tcp://0.0.0.0:5590"' in capsys.readouterr().out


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
    example = Path(__file__).parent.parent / "systemd" / "mocapd.toml"
    assert cli.main(["check-config", str(example)]) == 0
