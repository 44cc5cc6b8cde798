"""Typed TOML config: every bad key, type and value is named with the file, key path and expectation."""

import dataclasses
import logging
from typing import Literal

import pytest
from config_support import CAMERA, leaves

from mocapd.daemon.cli import main as cli
from mocapd.daemon.cli import replay, run
from mocapd.daemon.core import config
from mocapd.daemon.core.config import DaemonConfig, load, loads
from mocapd.daemon.core.errors import ConfigError, MocapError


@dataclasses.dataclass(frozen=True)
class Inner:
    rate_hz: float = config.setting(100.0, gt=0, le=1000)
    names: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str
    mode: Literal["a", "b"] = "a"
    count: int = config.setting(3, ge=1)
    pair: tuple[int, int] = (1, 2)
    inner: Inner = Inner()
    items: tuple[Inner, ...] = ()


def test_defaults_and_values_load_into_frozen_dataclasses():
    out = loads(Outer, 'name = "x"\ncount = 4\n[inner]\nrate_hz = 250\nnames = ["p", "q"]\n', source="t.toml")
    assert out == Outer(name="x", count=4, inner=Inner(rate_hz=250.0, names=("p", "q")))
    assert isinstance(out.inner.rate_hz, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.count = 5


@pytest.mark.parametrize(
    "text, message",
    [
        (
            'name = "x"\ncolour = 1',
            "t.toml: colour: unknown key (expected one of: count, inner, items, mode, name, pair)",
        ),
        ('name = "x"\n[inner]\nrate = 5', "t.toml: inner.rate: unknown key (expected one of: names, rate_hz)"),
        ('name = "x"\n[inner]\nrate_hx = 5', "t.toml: inner.rate_hx: unknown key (did you mean 'rate_hz'?)"),
        ('name = "x"\nMODE = "b"', "t.toml: MODE: unknown key (did you mean 'mode'?)"),
        ("name = 3", "t.toml: name: expected a string, got 3"),
        ('name = "x"\ncount = "3"', "t.toml: count: expected an integer, got '3'"),
        ('name = "x"\ncount = true', "t.toml: count: expected an integer"),
        ('name = "x"\ncount = 0', "t.toml: count: expected an integer >= 1, got 0"),
        ('name = "x"\n[inner]\nrate_hz = 0', "t.toml: inner.rate_hz: expected a number > 0 and <= 1000, got 0"),
        (
            'name = "x"\n[inner]\nrate_hz = 2000.5',
            "t.toml: inner.rate_hz: expected a number > 0 and <= 1000, got 2000.5",
        ),
        ('name = "x"\n[inner]\nnames = ["a", 2]', "t.toml: inner.names[1]: expected a string, got 2"),
        ('name = "x"\nmode = "c"', "t.toml: mode: expected one of 'a', 'b', got 'c'"),
        ('name = "x"\npair = [1, 2, 3]', "t.toml: pair: expected an array of 2 values"),
        ('name = "x"\n[[items]]\nrate_hz = -1', "t.toml: items[0].rate_hz: expected a number > 0"),
        ('name = "x"\ninner = 5', "t.toml: inner: expected a table, got 5"),
        ("count = 2", "t.toml: name: required key is missing"),
        ('name = "x"\nname = "y"', "t.toml: not valid TOML"),
    ],
)
def test_bad_input_names_file_key_and_expectation(text, message):
    with pytest.raises(ConfigError) as e:
        loads(Outer, text, source="t.toml")
    assert message in str(e.value)
    assert isinstance(e.value, MocapError)


def test_ignored_collects_unknown_keys_but_near_misses_stay_errors():
    text = 'name = "x"\ncolour = 1\n[inner]\nrate = 5\n[[items]]\n[[items]]\nrate_hz = 7\nunit = "Hz"\n'
    ignored: list[str] = []
    out = loads(Outer, text, source="t.toml", ignored=ignored)
    assert ignored == ["colour", "inner.rate", "items[1].unit"]
    assert out == Outer(name="x", items=(Inner(), Inner(rate_hz=7.0)))
    with pytest.raises(ConfigError, match=r"t.toml: items\[0\].NAMES: unknown key \(did you mean 'names'\?\)"):
        loads(Outer, 'name = "x"\n[[items]]\nNAMES = []\n', source="t.toml", ignored=[])


def test_files_missing_or_not_text_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: cannot read"):
        load(DaemonConfig, tmp_path / "nope.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00 = 1")
    with pytest.raises(ConfigError, match="bin.toml: not UTF-8"):
        load(DaemonConfig, binary)


def test_daemon_config_round_trips_through_dumps(tmp_path):
    path = tmp_path / "mocapd.toml"
    path.write_text('[log]\nlevel = "DEBUG"\n[model]\nmarkerset = "bmc-cortex"\nmin_tracking_markers = 4\n')
    cfg = load(DaemonConfig, path)
    assert cfg.model.min_tracking_markers == 4 and cfg.log.level == "DEBUG"
    assert loads(DaemonConfig, config.dumps(cfg), source="again") == cfg
    path.write_text("[model]\nmin_tracking_markers = 2\n")
    with pytest.raises(ConfigError, match=r"mocapd.toml: model.min_tracking_markers: expected an integer >= 3, got 2"):
        load(DaemonConfig, path)


def test_example_config_is_valid():
    from conftest import ROOT

    cfg = load(DaemonConfig, ROOT / "systemd" / "mocapd.toml")
    assert cfg.model.markerset == "lower-extremity"


def test_example_config_shows_the_defaults_of_the_daemon_sections():
    from conftest import ROOT

    cfg = load(DaemonConfig, ROOT / "systemd" / "mocapd.toml")
    sections = ("sync", "publish", "control", "detect", "correspond", "labelling", "tracking")
    assert [getattr(cfg, s) for s in sections] == [getattr(DaemonConfig(), s) for s in sections]


@pytest.mark.parametrize(
    "text, message",
    [
        ('[sync]\nmode = "ptp"', "sync.mode: expected one of 'hardware', 'software'"),
        ("[sync]\ndeadline_ms = 0", "sync.deadline_ms: expected a number > 0 and <= 1000, got 0"),
        ("[publish]\nsend_hwm = 0", "publish.send_hwm: expected an integer >= 1"),
        ("[publish]\nendpoint = 5570", "publish.endpoint: expected a string, got 5570"),
        ("[control]\nmax_request_bytes = 10", "control.max_request_bytes: expected an integer >= 256"),
        ("[control]\nport = 1", "control.port: unknown key"),
        ("[contrl]\nport = 1", r"contrl: unknown key \(did you mean 'control'\?\)"),
        ("[sync]\ndeadline_sm = 5", r"sync.deadline_sm: unknown key \(did you mean 'deadline_ms'\?\)"),
        ("[pipeline]\nrealtime_priority = 1", "pipeline: realtime_priority = 1: expected 0 .* or 2–99"),
        ("[pipeline]\nrealtime_priority = 100", "pipeline.realtime_priority: expected an integer >= 0 and <= 99"),
        ("[pipeline]\ncpu_latency_us = -1", "pipeline.cpu_latency_us: expected an integer >= 0 and <= 100000, got -1"),
        ("[detect]\nthreshold_dn = 0", "detect.threshold_dn: expected an integer >= 1 and <= 254, got 0"),
        ('[detect]\nmask = "m.png"', "detect.mask: unknown key"),  # a mask is one camera's
        (
            "[detect.cameras.cam0]\nmin_roundness = 1.5",
            "detect.cameras.cam0.min_roundness: expected a number >= 0 and <= 1",
        ),
        ("[correspond]\nepipolar_px = 0", "correspond.epipolar_px: expected a number > 0, got 0"),
        ("[correspond]\nrefine_steps = 0.5", "correspond.refine_steps: expected an integer, got 0.5"),
        ("[labelling]\ndoubt_sigma = 2", r"labelling.doubt_sigma: unknown key \(did you mean 'doubt_sigmas'\?\)"),
        ("[tracking]\ncoast_frames = -1", "tracking.coast_frames: expected an integer >= 0, got -1"),
    ],
)
def test_daemon_sections_name_their_bad_keys(text, message):
    with pytest.raises(ConfigError, match=message):
        loads(DaemonConfig, text, source="mocapd.toml")


def test_every_daemon_key_is_documented_and_in_the_example():
    from conftest import ROOT

    doc = (ROOT / "docs" / "configuration.md").read_text()
    example = (ROOT / "systemd" / "mocapd.toml").read_text()
    for path, _, name in leaves(DaemonConfig):
        documented = path.split("[]")[0]  # an array of tables has one row
        assert f"`{documented}`" in doc, f"{documented} not in configuration.md"
        assert f"{name} =" in example, f"{path} not in systemd/mocapd.toml"
        if CAMERA in path:  # shown as a table of its own
            assert f"[{path.split(CAMERA)[0]}" in example, f"{path}: no such table in systemd/mocapd.toml"


def test_detect_takes_tables_of_the_configured_cameras_only():
    cameras = '[[capture.cameras]]\nid = "left"\nurl = "sim://cam0"\n[[capture.cameras]]\nid = "right"\nurl = "x://"\n'
    cfg = loads(
        DaemonConfig,
        cameras + '[detect]\nthreshold_dn = 50\n[detect.cameras.left]\nthreshold_dn = 60\nmask = "left.png"\n',
        source="mocapd.toml",
    )
    assert cfg.detect.threshold_dn == 50 and set(cfg.detect.cameras) == {"left"}
    assert cfg.detect.cameras["left"] == config.CameraDetectConfig(threshold_dn=60, mask="left.png")
    assert loads(DaemonConfig, config.dumps(cfg), source="again") == cfg
    with pytest.raises(
        ConfigError,
        match=r"^mocapd.toml: top level: detect.cameras.centre: no camera 'centre' in "
        r"capture.cameras \(configured: left, right\)$",
    ):
        loads(DaemonConfig, cameras + "[detect.cameras.centre]\nthreshold_dn = 60\n", source="mocapd.toml")
    with pytest.raises(
        ConfigError,
        match=r"mocapd.toml: detect.cameras.left.threshold_dn: expected an integer >= 1 "
        r"and <= 254, got 255",
    ):
        loads(DaemonConfig, cameras + "[detect.cameras.left]\nthreshold_dn = 255\n", source="mocapd.toml")


@pytest.fixture
def root_logging():
    """The root logger's handlers and level put back after the test (the entry point sets them)."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield root
    root.handlers[:], root.level = handlers, level


@pytest.mark.parametrize(
    "command, module, function", [(["run"], run, "_run"), (["replay", "session"], replay, "_replay")]
)
def test_the_log_level_is_the_configs_unless_the_command_line_gives_one(
    tmp_path, monkeypatch, root_logging, capsys, command, module, function
):
    levels = []
    monkeypatch.setattr(module, function, lambda args: levels.append(root_logging.level) or 0)
    path = tmp_path / "mocapd.toml"
    path.write_text('[log]\nlevel = "WARNING"\n')
    assert cli.main([*command, "--config", str(path)]) == 0
    assert cli.main(["--log-level", "DEBUG", *command, "--config", str(path)]) == 0
    assert cli.main(["--log-level", "ERROR", *command]) == 0
    assert cli.main(command) == 0
    assert levels == [logging.WARNING, logging.DEBUG, logging.ERROR, logging.INFO]
    path.write_text('[log]\nlevel = "LOUD"\n')
    assert cli.main([*command, "--config", str(path)]) == 1 and levels == levels[:4]
    assert (
        "mocapd.toml: log.level: expected one of 'DEBUG', 'INFO', 'WARNING', 'ERROR', got 'LOUD'"
        in capsys.readouterr().err
    )


def test_the_simulators_cameras_take_detect_tables_by_their_ids():
    """``mocapd run --sim`` with a config that names no cameras: its [detect.cameras.*] are the simulator's, checked
    when the simulator is set up (a ConfigError, not a traceback)."""
    from mocapd.daemon.cli import run
    from mocapd.sim import world as sim_world

    cfg, world = run.sim_config(loads(DaemonConfig, "[detect.cameras.cam3]\nthreshold_dn = 60\n", source="sim.toml"))
    try:
        assert cfg.detect.cameras["cam3"].threshold_dn == 60 and "cam3" in [c.id for c in cfg.capture.cameras]
    finally:
        world.close()
        sim_world.install(None)
    with pytest.raises(ConfigError, match="detect.cameras.left: the simulator has no camera 'left'"):
        run.sim_config(loads(DaemonConfig, "[detect.cameras.left]\nthreshold_dn = 60\n", source="sim.toml"))
