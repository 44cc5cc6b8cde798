"""``mocapd node`` refuses what it cannot run, with the problem named, and returns: a camera that is not there, a
central daemon off loopback without CURVE keys, a key file that does not exist."""

from __future__ import annotations

import pytest

from mocapd.daemon.cli import main as cli

CAMERA = '[capture]\ncameras = [{ id = "c0", url = "file:///nonexistent/cam0" }]\n'


@pytest.mark.parametrize(
    ("central", "error"),
    [
        ("", "file:///nonexistent/cam0: /nonexistent/cam0 is neither a video"),
        ('[central]\nendpoint = "tcp://10.1.2.3:5572"\n', "is not loopback and has no CURVE keys"),
        (
            '[central]\ncurve_server_key = "/nonexistent/central.key"\ncurve_secret_key = "/nonexistent/n.secret"\n',
            "central.curve_server_key: cannot read /nonexistent/central.key",
        ),
    ],
    ids=["no camera", "no keys", "no key file"],
)
def test_a_node_that_cannot_run_says_why_and_exits_1(tmp_path, capsys, central, error):
    path = tmp_path / "node.toml"
    path.write_text('name = "gait-a"\n' + central + CAMERA)
    assert cli.main(["node", "--config", str(path)]) == 1
    assert error in capsys.readouterr().err
