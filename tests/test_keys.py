"""Keys for every way of starting (issue 28, items 2, 3 and 6): the default key file that
`bilateral keygen` writes and every process reads, the refusal to run keyless, keys never on a
command line nor in a file the demo writes, relative key files, weak keys, the mode message,
and link counters kept across a reset."""
from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from common.errors import ConfigError, UserError
from common.runtime import auth
from common.runtime.loop import RealtimeConfig
from common.runtime.transport import free_tcp_port
from tests.proc_util import ROOT, key_home

KEY_HEX = "hex:" + bytes(range(32)).hex()


def _env(tmp_path, **extra) -> dict:
    """A user with an empty config directory and no BILATERAL_KEY."""
    env = {k: v for k, v in os.environ.items() if k != "BILATERAL_KEY"}
    env.update(XDG_CONFIG_HOME=str(tmp_path / "cfg"), PYTHONPATH=str(ROOT), **extra)
    return env


def _cli(args, env, cwd=ROOT, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "common.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


# ---------------------------------------------------------------- the default key file

def test_default_key_path_follows_xdg():
    assert auth.default_key_path({"XDG_CONFIG_HOME": "/x/cfg", "HOME": "/h"}) == Path("/x/cfg/bilateral/key")
    assert auth.default_key_path({"HOME": "/h"}) == Path("/h/.config/bilateral/key")
    # a relative XDG_CONFIG_HOME is invalid (XDG spec): ignored
    assert auth.default_key_path({"XDG_CONFIG_HOME": "cfg", "HOME": "/h"}) == Path("/h/.config/bilateral/key")


def test_keygen_without_argument_writes_the_default_key_file(tmp_path):
    env = _env(tmp_path)
    r = _cli(["keygen"], env)
    path = tmp_path / "cfg" / "bilateral" / "key"
    assert r.returncode == 0 and str(path) in r.stdout, r.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    key = auth.read_key_file(path)
    assert len(key) == 32
    r = _cli(["keygen"], env)
    assert r.returncode == 2 and "exists (--force replaces it)" in r.stderr
    assert auth.read_key_file(path) == key


def test_find_key_order_and_the_default_file(tmp_path):
    env = {"XDG_CONFIG_HOME": str(tmp_path / "cfg")}
    rt = RealtimeConfig()
    assert auth.find_key(rt, env) == (None, "")
    path = auth.default_key_path(env)
    path.parent.mkdir(parents=True)
    auth.write_key_file(path)
    key, where = auth.find_key(rt, env)
    assert key == auth.read_key_file(path) and where == str(path)
    assert auth.find_key(dataclasses.replace(rt, default_key=False), env) == (None, "")
    assert auth.find_key(rt, env, default_file=False) == (None, "")
    # BILATERAL_KEY, then realtime.key, then realtime.key_file come first
    assert auth.find_key(rt, dict(env, BILATERAL_KEY=KEY_HEX)) == (bytes(range(32)), "$BILATERAL_KEY")
    other = tmp_path / "other"
    auth.write_key_file(other)
    assert auth.find_key(dataclasses.replace(rt, key_file=str(other)), env)[0] == auth.read_key_file(other)


def test_require_key_refuses_keyless_pins_the_default_and_insecure_means_no_key(tmp_path):
    env = {"XDG_CONFIG_HOME": str(tmp_path / "cfg")}
    rt = RealtimeConfig()
    with pytest.raises(UserError, match="bilateral keygen") as e:
        auth.require_key("slave", rt, insecure=False, environ=env)
    assert "--insecure" in str(e.value)
    rt2, key, where = auth.require_key("slave", rt, insecure=True, environ=env)
    assert key is None and rt2.default_key is False
    path = auth.write_key_file(auth.default_key_path(env)) if auth.default_key_path(env).parent.mkdir(
        parents=True) is None else None
    rt3, key, where = auth.require_key("slave", rt, insecure=False, environ=env)
    assert key is not None and rt3.key_file == str(path)   # pinned: every later read gets this one
    # --insecure skips the default file; with a key given it is an error (two meanings)
    assert auth.require_key("slave", rt, insecure=True, environ=env)[1] is None
    with pytest.raises(UserError, match="--insecure with a key"):
        auth.require_key("slave", rt, insecure=True, environ=dict(env, BILATERAL_KEY=KEY_HEX))


# ---------------------------------------------------------------- weak keys, modes, paths

@pytest.mark.parametrize("text", ["a" * 16, "ab" * 8, "passwordpassword", "hex:" + "00" * 32,
                                  "hex:" + "0102" * 16, "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaab"])
def test_weak_keys_are_refused_with_a_clear_error(text, tmp_path):
    with pytest.raises(ConfigError, match="weak key") as e:
        auth.resolve_key(RealtimeConfig(key=text), environ={}, default_file=False)
    assert "bilateral keygen" in str(e.value)
    with pytest.raises(ConfigError, match="weak key"):
        auth.resolve_key(RealtimeConfig(), environ={"BILATERAL_KEY": text}, default_file=False)
    path = tmp_path / "k"
    path.write_text(text + "\n")
    path.chmod(0o600)
    with pytest.raises(ConfigError, match="weak key"):
        auth.read_key_file(path)


@pytest.mark.parametrize("text", [auth.generate_key(), "0123456789abcdef", "hmac-key-for-the-acl-test-0123456789",
                                  "hex:" + bytes(range(16)).hex()])
def test_keys_with_enough_distinct_bytes_are_taken(text):
    assert auth.resolve_key(RealtimeConfig(key=text), environ={}, default_file=False)


@pytest.mark.parametrize("mode,words,not_words", [
    (0o620, ["can be written by group"], ["read"]),
    (0o640, ["can be read by group"], ["written", "others"]),
    (0o604, ["can be read by others"], ["group"]),
    (0o666, ["can be read and written by group", "can be read and written by others"], []),
    (0o700, ["---"], []),  # placeholder, replaced below: owner bits only are fine
])
def test_the_mode_message_says_which_bits_are_wrong(mode, words, not_words, tmp_path):
    path = tmp_path / "key"
    auth.write_key_file(path)
    path.chmod(mode)
    if mode & 0o077 == 0:
        assert auth.read_key_file(path)
        return
    with pytest.raises(ConfigError) as e:
        auth.read_key_file(path)
    msg = str(e.value)
    assert f"mode {mode:o}" in msg and "chmod 600" in msg, msg
    for w in words:
        assert w in msg, msg
    for w in not_words:
        assert w not in msg.split("(mode")[0].split(str(path))[-1], msg


def test_a_relative_key_file_is_made_absolute_once(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rt = auth.pin_key_file(RealtimeConfig(key_file="keys/k"))
    assert rt.key_file == str(tmp_path / "keys" / "k")
    assert auth.pin_key_file(RealtimeConfig()).key_file == ""


@pytest.mark.parametrize("item", ["realtime.key=abcdefghijklmnopqrstuvwxyz", "realtime.key=", " realtime.key = x",
                                  'realtime={key="abcdefghijklmnopqrstuvwxyz"}'])
def test_a_key_override_is_refused(item):
    with pytest.raises(ConfigError, match="command line") as e:
        auth.refuse_key_overrides(["sim.h_s=0.001", item])
    assert "BILATERAL_KEY" in str(e.value) and "key file" in str(e.value)


def test_other_overrides_pass():
    auth.refuse_key_overrides(["realtime.key_file=k", "realtime.duration_s=1", "sim.h_s", "link.mode=latest"])


# ---------------------------------------------------------------- real processes, started by hand

def test_by_hand_without_a_key_every_process_refuses_on_loopback_too(tmp_path):
    env = _env(tmp_path)
    for cmd in ("master", "slave", "netem"):
        r = _cli([cmd, "--duration-s", "1", "--base-port", str(free_tcp_port())], env)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert "no key" in r.stderr and "bilateral keygen" in r.stderr and "--insecure" in r.stderr, r.stderr


def test_by_hand_the_default_key_is_found_without_flags_and_insecure_runs_keyless(tmp_path):
    env = key_home(tmp_path)
    env["PYTHONPATH"] = str(ROOT)
    port = free_tcp_port()
    r = _cli(["master", "--duration-s", "1", "--no-realtime-priority", "--listen", f"tcp/127.0.0.1:{port}",
              "--set", "realtime.use_netem=false"], env)
    path = auth.default_key_path(env)
    assert r.returncode == 0, r.stderr
    assert f"authenticated with the key from {path}" in r.stdout, r.stdout
    env = _env(tmp_path / "empty")
    r = _cli(["netem", "--duration-s", "1", "--no-realtime-priority", "--insecure",
              "--base-port", str(free_tcp_port())], env)
    assert r.returncode == 0, r.stderr


def test_a_relative_key_file_reaches_the_demo_children_and_no_key_is_written(tmp_path):
    """Issue 28: a relative realtime.key_file was read by the children from the demo's root
    (the master died with a traceback), and demo --out wrote realtime.key in plain text into
    scenario.toml. Now the demo reads the key once and hands it on in the environment; what it
    writes has no key."""
    work = tmp_path / "work"
    (work / "keys").mkdir(parents=True)
    key_path = auth.write_key_file(work / "keys" / "k")
    key_text = key_path.read_text().strip()
    inline = "an-inline-key-from-a-scenario-file-0123456789"
    (work / "sc_file.toml").write_text('[realtime]\nkey_file = "keys/k"\n')
    (work / "sc_inline.toml").write_text(f'[realtime]\nkey = "{inline}"\n')
    env = _env(tmp_path)
    for name, secret in (("sc_file", key_text), ("sc_inline", inline)):
        out = tmp_path / f"out_{name}"
        _demo_until_both_sides_accept(work, env, out, ["--scenario", f"{name}.toml"])
        summary = json.loads((out / "summary.json").read_text())
        assert all(c in (0, -2, 130) for c in summary["exit_codes"].values()), summary["exit_codes"]
        for side in ("master", "slave"):
            link = summary[side]["link"]
            assert link["accepted"] > 0 and link["dropped"].get("bad_tag", 0) == 0 \
                and link["dropped"].get("missing_tag", 0) == 0, (side, link)
        for f in out.iterdir():
            if f.suffix in (".toml", ".json"):
                text = f.read_text()
                assert secret not in text and secret.removeprefix("hex:") not in text, f
        sc_text = (out / "scenario.toml").read_text()
        assert 'key = ""' in sc_text and 'key_file = ""' in sc_text and "default_key = false" in sc_text


def _demo_until_both_sides_accept(cwd, env, out, extra):
    """`bilateral demo --out out` in ``cwd`` until both sides' telemetry shows accepted
    packets (however long a loaded host takes to start them), then Ctrl-C."""
    import signal

    from common.runtime.transport import ZenohConfig
    from tests.test_faults import Watch

    base = free_tcp_port()
    while any(not _port_free(base + i) for i in range(1, 4)):
        base = free_tcp_port()
    demo = subprocess.Popen([sys.executable, "-m", "common.cli", "demo", *extra, "--no-dashboard",
                             "--no-realtime-priority", "--base-port", str(base), "--out", str(out),
                             "--set", "network.m2s.delay_ms=20", "--set", "network.s2m.delay_ms=20"],
                            cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = None
    try:
        watch = Watch(ZenohConfig(listen=(f"tcp/127.0.0.1:{base + 3}",),
                                  connect=tuple(f"tcp/127.0.0.1:{base + i}" for i in range(3))))
        for side in ("master", "slave"):
            got = watch.wait_for(side, lambda m: m["link"].get("accepted", 0) > 100, 120, t0=0.0)
            assert got is not None or demo.poll() is not None, f"{side}: no accepted packets"
    finally:
        if watch is not None:
            watch.close()
        demo.send_signal(signal.SIGINT)
        try:
            log = demo.communicate(timeout=60)[0]
        except subprocess.TimeoutExpired:
            demo.kill()
            log = demo.communicate()[0]
    assert demo.returncode == 0, log[-4000:]
    assert "authenticated with the configured key" in log, log[-4000:]


def _port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


# ---------------------------------------------------------------- counters across a reset

def test_a_reset_keeps_the_totals():
    from common.wire.link import Link, LinkConfig
    from common.wire.packet import Codec, Side
    from common.wire.sender import StateSender

    key = bytes(range(32))
    link = Link(LinkConfig(mode="latest"), 1e-3, Side.MASTER, key)
    sender = StateSender(Side.MASTER, Codec(key), 9)
    x = (0.0,) * 6
    t = 10 ** 9
    for j in range(5):
        link.receive(sender.encode(j, t + j * 10 ** 6, x, False), t + j * 10 ** 6)
    link.receive(b"x", t)
    link.receive(StateSender(Side.MASTER, Codec(None), 3).encode(0, t, x, False), t)  # untagged
    before = link.stats()
    assert before["accepted"] == 5 and before["total"]["accepted"] == 5
    link.reset(t + 10 ** 7)
    link.receive(b"y", t + 2 * 10 ** 7)
    s = link.stats()
    assert s["accepted"] == 0 and s["received"] == 1             # this session
    tot = s["total"]
    assert tot["accepted"] == 5 and tot["received"] == 8           # since the link was made
    assert tot["dropped"]["missing_tag"] == 1 and tot["dropped"]["short"] == 2
    assert tot["received"] == tot["accepted"] + sum(tot["dropped"].values())
