"""Bad configuration fails at start, naming the field and the reason."""
import subprocess
import sys

import pytest

from common.dataclass_io import to_dict
from common.errors import ConfigError
from common.scenario import Scenario, load_scenario


@pytest.mark.parametrize("override,field,reason", [
    ("sim.h_s=0", "sim.h_s", "> 0"),
    ("sim.h_s=-0.001", "sim.h_s", "> 0"),
    ("sim.hs=0.001", "sim.hs", "unknown key"),
    ("sim.duration_s='long'", "sim.duration_s", "number"),
    ("observer.p0_std=[0.005, 0.05]", "observer.p0_std", "3 entries"),
    ("observer.p0_std=[0.005, -0.05, 0.04]", "observer.p0_std[1]", "> 0"),
    ("observer.form=exotic", "observer.form", "one of"),
    ("controller.master.delta=1.5", "controller.master.delta", "(0, 1]"),
    ("network.m2s.delay_ms=-5", "network.m2s.delay_ms", ">= 0"),
    ("network.m2s='delay -5ms'", "network.m2s", ">= 0"),
    ("network.s2m='delay 5ms loss 120%'", "network.s2m", "100"),
    ("link.watchdog_timeout_ms=0", "link.watchdog_timeout_ms", "> 0"),
    ("arm.link_masses_kg=[1, 0, 1]", "arm.link_masses_kg[1]", "> 0"),
    ("arm.drive_timeout_ms=0", "arm.drive_timeout_ms", "> 0"),
    ("zenoh.mode=satellite", "zenoh.mode", "must be one of 'peer', 'client', 'router', got 'satellite'"),
    ("realtime.fair_slice_us=50", "realtime.fair_slice_us", "[100, 100000]"),
    ("realtime.telemetry_slack_us=-1", "realtime.telemetry_slack_us", ">= 0"),
    ("nosuchsection.x=1", "nosuchsection", "unknown key"),
])
def test_bad_field_is_named(override, field, reason):
    with pytest.raises(ConfigError) as e:
        load_scenario("paper", [override])
    assert e.value.field == field, str(e.value)
    assert reason in e.value.reason


def test_partial_table_keeps_other_defaults():
    sc = load_scenario("paper", ["controller.master.p=20"])
    assert sc.controller.master.p == 20
    assert sc.controller.master.damping == Scenario().controller.master.damping


def test_netem_text_and_table_forms():
    sc = load_scenario("paper", ["network.m2s='delay 120ms 10ms loss 1%'"])
    assert (sc.network.m2s.delay_ms, sc.network.m2s.jitter_ms, sc.network.m2s.loss_pct) == (120, 10, 1)
    assert sc.network.s2m.delay_ms == 300


def test_netem_text_inside_its_own_table_names_the_right_form(tmp_path):
    """`m2s = "..."` belongs under [network]; inside [network.m2s] the error says where it goes."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[network.m2s]\nm2s = "delay 300ms 20ms loss 1%"\n')
    with pytest.raises(ConfigError) as e:
        load_scenario(str(bad))
    assert e.value.field == "network.m2s.m2s"
    assert e.value.reason.startswith('unknown key; text replaces the whole table: write '
                                     'm2s = "delay 300ms 20ms loss 1%" under [network], or fields such as '
                                     'delay_ms = 300 under [network.m2s]')
    good = tmp_path / "good.toml"
    good.write_text('[network]\nm2s = "delay 300ms 20ms loss 1%"\n')
    sc = load_scenario(str(good))
    assert (sc.network.m2s.delay_ms, sc.network.m2s.jitter_ms, sc.network.m2s.loss_pct) == (300, 20, 1)
    with pytest.raises(ConfigError) as e:  # a number is no text: no hint
        load_scenario("paper", ["network.m2s.bogus=1"])
    assert e.value.reason.startswith("unknown key (known: ")


def test_printed_scenario_is_the_paper_as_printed():
    from common.control.config import DSMCConfig
    sc = load_scenario("printed")
    assert sc.controller.master == DSMCConfig() == sc.controller.slave
    assert sc.observer.form == "printed" and sc.operator.force_input == "lumped"


def test_round_trip_through_dict():
    from common.dataclass_io import from_dict
    sc = load_scenario("paper")
    assert from_dict(Scenario, to_dict(sc)) == sc


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="neither a file"):
        load_scenario("no_such_scenario")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nh_s = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(str(bad))


def test_cli_reports_user_error_without_traceback():
    r = subprocess.run([sys.executable, "-m", "common.cli", "sim", "--set", "sim.h_s=-1", "--duration-s", "0.1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "sim.h_s: must be > 0" in r.stderr
    assert "Traceback" not in r.stderr
