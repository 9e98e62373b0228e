"""Impairment configuration: tc-netem text, TOML through the project loader, errors."""
from __future__ import annotations

import dataclasses
import tomllib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.dataclass_io import from_dict, to_dict
from common.errors import ConfigError
from netem.core import Impairment, impairment_from_toml

EXAMPLE = ("delay 300ms 50ms 25% distribution normal loss gemodel 1% 30% reorder 5% gap 3 "
           "duplicate 1% corrupt 0.1% rate 2mbit limit 1000")


def test_from_netem_parses_the_example():
    imp = Impairment.from_netem(EXAMPLE)
    assert (imp.delay_ms, imp.jitter_ms, imp.delay_correlation_pct, imp.distribution) == (300, 50, 25, "normal")
    assert (imp.loss_model, imp.loss_ge_p_pct, imp.loss_ge_r_pct) == ("gemodel", 1, 30)
    assert (imp.loss_ge_1_h_pct, imp.loss_ge_1_k_pct) == (100, 0)  # tc defaults
    assert (imp.reorder_pct, imp.reorder_gap, imp.duplicate_pct, imp.corrupt_pct) == (5, 3, 1, 0.1)
    assert (imp.rate_bps, imp.limit_packets) == (2e6, 1000)


@pytest.mark.parametrize("text,field,value", [
    ("delay 1s", "delay_ms", 1000.0),
    ("delay 500us", "delay_ms", 0.5),
    ("delay 2.5ms", "delay_ms", 2.5),
    ("latency 10ms", "delay_ms", 10.0),
    ("delay 10ms 1000us", "jitter_ms", 1.0),
    ("rate 500kbit", "rate_bps", 5e5),
    ("rate 1gbit", "rate_bps", 1e9),
    ("rate 1mbps", "rate_bps", 8e6),  # tc: bps = bytes per second (case-insensitive)
    ("rate 100Kibit", "rate_bps", 102400),
    ("rate 64000", "rate_bps", 64000),  # bare rate: bits per second
    ("loss 3%", "loss_pct", 3.0),  # old syntax = random
    ("loss random 3% 25%", "loss_correlation_pct", 25.0),
    ("drop 3", "loss_pct", 3.0),  # percent sign optional, 'drop' alias
    ("dup 7%", "duplicate_pct", 7.0),  # tc accepts keyword prefixes
    ("corrupt 1% 10%", "corrupt_correlation_pct", 10.0),
    ("delay 10ms reorder 25% 50%", "reorder_correlation_pct", 50.0),
    ("delay 10ms reorder 25%", "reorder_gap", 1),  # tc sets gap 1
    ("rate 1mbit -4", "packet_overhead_bytes", -4),
    ("rate 1mbit 0 53 5", "cell_overhead_bytes", 5),
    ("slot 1ms 5ms packets 10 bytes 64kb", "slot_bytes", 65536),
    ("slot 2ms", "slot_max_ms", 2.0),
    ("loss state 1% 20% 5% 30% 0.5%", "loss_p14_pct", 0.5),
    ("loss state 4%", "p31_pct", 96.0),  # tc default p31 = 1 - p13
    ("loss gemodel 2% 40% 80% 1%", "loss_ge_1_k_pct", 1.0),
    ("loss gemodel 2%", "ge_r_pct", 98.0),  # tc default r = 1 - p
    ("limit 50", "limit_packets", 50),
    ("delay 1ms delay 2ms", "delay_ms", 2.0),  # tc: the last one wins
    ("corrupt 1% corrupt_mode payload", "corrupt_mode", "payload"),
    ("corrupt 1%", "corrupt_mode", "drop"),
    ("delay 10ms 1ms 20% correlated_jitter", "correlated_jitter", True),
    ("rate 1mbit frame_overhead 0", "frame_overhead_bytes", 0),
    ("rate 1mbit", "frame_overhead_bytes", 42),
    ("delay 100ms 10ms preserve_order", "preserve_order", True),
])
def test_from_netem_units_and_defaults(text, field, value):
    assert getattr(Impairment.from_netem(text), field) == value


@pytest.mark.parametrize("text,needle", [
    ("delay abc", "'delay'"),
    ("delay 10parsecs", "unknown time unit"),
    ("delay", "'delay' needs a value"),
    ("loss 120%", "'loss random'"),
    ("loss gemodel", "'loss gemodel p' needs a value"),
    ("loss gemodel x", "'loss gemodel p'"),
    ("loss bursty 3%", "unknown loss model"),
    ("frobnicate 3", "unknown option 'frobnicate'"),
    ("reorder 5%", "without specifying some delay"),
    ("delay 10ms gap 3", "gap specified without reorder"),
    ("delay 10ms distribution normal", "no latency and jitter"),
    ("delay 10ms 5ms distribution gamma", "gamma.dist"),
    ("rate 2mfoo", "unknown rate unit"),
    ("rate 10%", "link speed"),
    ("delay 500", "has no unit"),
    ("corrupt 1% corrupt_mode maybe", "'corrupt_mode'"),
    ("frame_overhead -1", "'frame_overhead'"),
    ("delay 10ms 5ms 150%", "'delay correlation'"),
    ("slot 5ms 1ms", "max_delay"),
    ("limit -3", "'limit'"),
    ("loss 1% loss 2%", "given twice"),
    ("loss 1% ecn", "'ecn' is not supported"),
])
def test_from_netem_bad_text_names_the_token(text, needle):
    with pytest.raises(ConfigError) as exc:
        Impairment.from_netem(text)
    assert exc.value.field == "netem"
    assert needle in exc.value.reason


def imp_strategy():
    pct = st.one_of(st.just(0.0), st.floats(0.01, 100, allow_nan=False).map(lambda x: round(x, 3)))
    ms = st.one_of(st.just(0.0), st.floats(0.001, 5000, allow_nan=False).map(lambda x: round(x, 4)))

    @st.composite
    def build(draw):
        kw = dict(
            delay_ms=draw(ms), jitter_ms=draw(ms), delay_correlation_pct=draw(pct),
            duplicate_pct=draw(pct), duplicate_correlation_pct=draw(pct),
            corrupt_pct=draw(pct), corrupt_correlation_pct=draw(pct),
            limit_packets=draw(st.integers(0, 100_000)), preserve_order=draw(st.booleans()),
            corrupt_mode=draw(st.sampled_from(["drop", "payload"])), correlated_jitter=draw(st.booleans()),
            frame_overhead_bytes=draw(st.sampled_from([42, 0, 28])),
        )
        if kw["delay_ms"] and kw["jitter_ms"]:
            kw["distribution"] = draw(st.sampled_from(["uniform", "normal", "pareto", "paretonormal"]))
        if kw["delay_ms"]:
            kw["reorder_pct"] = draw(pct)
            if kw["reorder_pct"]:
                kw["reorder_correlation_pct"] = draw(pct)
                kw["reorder_gap"] = draw(st.integers(1, 10))
        model = draw(st.sampled_from(["random", "state", "gemodel"]))
        kw["loss_model"] = model
        if model == "random":
            kw["loss_pct"], kw["loss_correlation_pct"] = draw(pct), draw(pct)
        elif model == "state":
            p13 = draw(st.floats(0, 50).map(lambda x: round(x, 2)))
            kw["loss_p13_pct"] = p13
            kw["loss_p14_pct"] = draw(st.floats(0, 50).map(lambda x: round(x, 2)))
            kw["loss_p31_pct"] = draw(st.one_of(st.none(), st.floats(0, 50).map(lambda x: round(x, 2))))
            p31 = 100 - p13 if kw["loss_p31_pct"] is None else kw["loss_p31_pct"]
            kw["loss_p32_pct"] = draw(st.floats(0, 100 - p31).map(lambda x: round(x, 2)))
            if p31 + kw["loss_p32_pct"] > 100:
                kw["loss_p32_pct"] = 0.0
            kw["loss_p23_pct"] = draw(pct)
        else:
            kw["loss_ge_p_pct"] = draw(pct)
            kw["loss_ge_r_pct"] = draw(st.one_of(st.none(), pct))
            kw["loss_ge_1_h_pct"] = draw(pct)
            kw["loss_ge_1_k_pct"] = draw(pct)
        if draw(st.booleans()):
            kw["rate_bps"] = draw(st.sampled_from([1e3, 2e6, 1e9, 123456.0, 1.5e6]))
            kw["packet_overhead_bytes"] = draw(st.integers(-20, 100))
            kw["cell_size_bytes"] = draw(st.sampled_from([0, 53]))
            kw["cell_overhead_bytes"] = draw(st.integers(0, 10))
        if draw(st.booleans()):
            kw["slot_min_delay_ms"] = draw(st.floats(0.1, 10).map(lambda x: round(x, 3)))
            kw["slot_max_delay_ms"] = draw(st.one_of(st.none(), st.just(kw["slot_min_delay_ms"] + 1.5)))
            kw["slot_packets"] = draw(st.integers(0, 20))
            kw["slot_bytes"] = draw(st.sampled_from([0, 1500, 64000]))
        return Impairment(**kw)

    return build()


@settings(max_examples=300, deadline=None)
@given(imp=imp_strategy())
def test_to_netem_from_netem_round_trip(imp):
    text = imp.to_netem()
    back = Impairment.from_netem(text)
    assert back.resolved() == imp.resolved(), text
    assert back.to_netem() == text


def test_to_netem_of_a_perfect_link():
    assert Impairment().to_netem() == "limit 1000"
    assert Impairment.from_netem("") == Impairment()


@pytest.mark.parametrize("kw,field", [
    (dict(delay_ms=-1.0), "delay_ms"),
    (dict(jitter_ms=float("nan")), "jitter_ms"),
    (dict(loss_pct=101.0), "loss_pct"),
    (dict(duplicate_pct=-0.5), "duplicate_pct"),
    (dict(rate_bps=-5.0), "rate_bps"),
    (dict(limit_packets=-1), "limit_packets"),
    (dict(corrupt_mode="flip"), "corrupt_mode"),
    (dict(frame_overhead_bytes=-1), "frame_overhead_bytes"),
    (dict(correlated_jitter=1), "correlated_jitter"),
    (dict(reorder_pct=5.0), "reorder_pct"),  # needs a delay
    (dict(delay_ms=5.0, reorder_pct=5.0, reorder_gap=0), "reorder_gap"),
    (dict(distribution="gamma"), "distribution"),
    (dict(loss_ge_p_pct=1.0), "loss_ge_p_pct"),  # gemodel parameter with loss_model random
    (dict(loss_model="gemodel", loss_pct=3.0), "loss_pct"),
    (dict(loss_model="state", loss_p13_pct=60.0, loss_p14_pct=50.0), "loss_p14_pct"),
    (dict(slot_min_delay_ms=5.0, slot_max_delay_ms=1.0), "slot_max_delay_ms"),
    (dict(limit_packets=2.5), "limit_packets"),
])
def test_bad_values_raise_config_error_naming_the_field(kw, field):
    with pytest.raises(ConfigError) as exc:
        Impairment(**kw)
    assert exc.value.field == field


TOML = """
[link]
delay_ms = 300
jitter_ms = 50
distribution = "normal"
loss_model = "gemodel"
loss_ge_p_pct = 1
loss_ge_r_pct = 30
rate_bps = 2e6
limit_packets = 1000
preserve_order = true
"""


def test_from_toml_through_the_project_loader():
    data = tomllib.loads(TOML)["link"]
    imp = from_dict(Impairment, data)
    assert imp.delay_ms == 300.0 and isinstance(imp.delay_ms, float)
    assert imp.loss_ge_r_pct == 30.0 and imp.preserve_order is True
    assert from_dict(Impairment, to_dict(imp)) == imp


def test_from_toml_errors_name_the_field():
    with pytest.raises(ConfigError) as exc:
        from_dict(Impairment, {"delay_ms": "fast"})
    assert exc.value.field == "delay_ms"
    with pytest.raises(ConfigError) as exc:
        from_dict(Impairment, {"delay": 3})
    assert exc.value.field == "delay"
    with pytest.raises(ConfigError) as exc:
        from_dict(Impairment, {"loss_pct": 300})
    assert exc.value.field == "loss_pct"
    with pytest.raises(ConfigError) as exc:
        from_dict(Impairment, {"distribution": "gamma"})
    assert exc.value.field == "distribution"


def test_impairment_from_toml_accepts_text_table_and_mixed():
    a = impairment_from_toml(tomllib.loads('netem = "delay 300ms 50ms distribution normal"')["netem"])
    assert (a.delay_ms, a.jitter_ms, a.distribution) == (300.0, 50.0, "normal")
    b = impairment_from_toml({"delay_ms": 300, "jitter_ms": 50, "distribution": "normal"})
    assert a == b
    c = impairment_from_toml({"netem": "delay 300ms 50ms", "preserve_order": True})
    assert c.preserve_order and c.delay_ms == 300.0
    with pytest.raises(ConfigError) as exc:
        impairment_from_toml({"netem": "delay 300ms", "delay_mss": 3})
    assert exc.value.field == "delay_mss"
    with pytest.raises(ConfigError) as exc:
        impairment_from_toml("delay fast")
    assert exc.value.field == "netem"


def test_replace_revalidates():
    with pytest.raises(ConfigError):
        dataclasses.replace(Impairment(), loss_pct=-1.0)
