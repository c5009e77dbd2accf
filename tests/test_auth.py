"""Keys (load/generate/write) and the anti-replay windows."""

from __future__ import annotations

import hashlib
import hmac
import os
import stat

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ris_core.net.auth import (
    ReplayVerdict,
    ReplayWindow,
    SecretKey,
    SeqWindow,
    compute_tag,
    generate_key,
    load_key,
    verify_tag,
    write_key_file,
)
from ris_core.errors import ConfigError

HEX = "00112233445566778899aabbccddeeff" * 2


# ------------------------------------------------------------------------------------- keys


def test_generate_key_is_32_random_bytes_in_hex():
    a, b = generate_key(), generate_key()
    assert len(bytes.fromhex(a)) == 32 and a != b


def test_write_key_file_mode_0600_and_load(tmp_path):
    old = os.umask(0)  # even with a permissive umask the file must be private
    try:
        path = write_key_file(tmp_path / "k.hex")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = load_key(path)
    assert key == bytes.fromhex(path.read_text().strip())
    assert len(key) == 32


def test_write_key_file_refuses_to_overwrite(tmp_path):
    path = write_key_file(tmp_path / "k.hex")
    first = path.read_text()
    with pytest.raises(ConfigError, match="exists"):
        write_key_file(path)
    assert path.read_text() == first
    path.chmod(0o644)
    write_key_file(path, overwrite=True)
    assert path.read_text() != first
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_key_never_in_repr_or_str(tmp_path):
    path = tmp_path / "k"
    path.write_text(f"# testbed key\n{HEX}\n")
    path.chmod(0o600)  # a key others can read is refused (test_key_file_readable_by_others_is_refused)
    key = load_key(path)
    assert isinstance(key, SecretKey) and key == bytes.fromhex(HEX)
    for text in (repr(key), str(key), f"{key}", repr({"key": key})):
        assert "0011" not in text and "\\x00" not in text


@pytest.mark.parametrize(
    "content, match",
    [
        ("zz" * 32, "not valid hex"),
        ("abc", "not valid hex"),  # odd length
        ("00" * 8, "too short"),
        ("", "no key"),
        ("# only a comment\n", "no key"),
    ],
)
def test_malformed_key_file_names_the_file(tmp_path, content, match):
    path = tmp_path / "bad.key"
    path.write_text(content)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match=match) as err:
        load_key(path)
    assert str(path) in str(err.value)
    if content:
        assert content.strip() not in str(err.value) or content.startswith("#")


def test_unreadable_key_file(tmp_path):
    with pytest.raises(ConfigError, match="missing.key"):
        load_key(tmp_path / "missing.key")
    binary = tmp_path / "bin.key"
    binary.write_bytes(b"\xff\xfe")
    binary.chmod(0o600)
    with pytest.raises(ConfigError, match="bin.key"):
        load_key(binary)


def test_key_from_environment():
    assert load_key(env="RIS_KEY", environ={"RIS_KEY": HEX}) == bytes.fromhex(HEX)
    with pytest.raises(ConfigError, match="RIS_KEY"):
        load_key(env="RIS_KEY", environ={})
    with pytest.raises(ConfigError, match="RIS_KEY"):
        load_key(env="RIS_KEY", environ={"RIS_KEY": "nothex"})
    with pytest.raises(ConfigError):
        load_key()


def test_tags():
    key = bytes.fromhex(HEX)
    tag = compute_tag(key, b"hello")
    assert len(tag) == 32
    assert verify_tag(key, b"hello", tag)
    assert not verify_tag(key, b"hellO", tag)
    assert not verify_tag(bytes(32), b"hello", tag)


def test_tags_of_several_keys_in_turn_are_each_keys_own():
    # each key's HMAC is keyed once and copied per tag: keys used in turn never mix
    keys = [bytes.fromhex(HEX), bytes(range(32)), SecretKey(bytes(range(1, 33))), bytearray(b"k" * 40)]
    for _ in range(2):
        for key in keys:
            for data in (b"", b"hello", bytes(300)):
                assert compute_tag(key, data) == hmac.digest(bytes(key), data, hashlib.sha256)


# ------------------------------------------------------------------------------------- replay


def test_in_order_and_duplicates():
    w = SeqWindow(128)
    for seq in range(1, 300):
        assert w.accept(seq) is ReplayVerdict.OK
    assert w.accept(299) is ReplayVerdict.DUPLICATE
    assert w.accept(250) is ReplayVerdict.DUPLICATE
    assert w.top == 299


def test_reordered_within_window():
    w = SeqWindow(128)
    assert w.accept(100) is ReplayVerdict.OK
    assert w.accept(90) is ReplayVerdict.OK  # late but within the window, first time seen
    assert w.accept(95) is ReplayVerdict.OK
    assert w.accept(90) is ReplayVerdict.DUPLICATE
    assert w.accept(101) is ReplayVerdict.OK


def test_too_old_boundary():
    w = SeqWindow(128)
    w.accept(1000)
    assert w.accept(1000 - 128) is ReplayVerdict.TOO_OLD  # window is (top-128, top]
    assert w.accept(1000 - 127) is ReplayVerdict.OK


def test_bitmap_wraps_and_clears_stale_bits():
    # 64-bit blocks in a ring of 3 (window 128): after a big jump the ring is reused, and the
    # bits of seqs from the previous turn must not make fresh seqs look like duplicates.
    w = SeqWindow(128)
    for seq in range(0, 192):
        assert w.accept(seq) is ReplayVerdict.OK
    for seq in range(192, 192 + 64 * 5, 3):  # several full turns of the ring, with gaps
        assert w.accept(seq) is ReplayVerdict.OK
    top = w.top
    # every skipped seq still inside the window is fresh
    for seq in range(top - 127, top):
        if (seq - 192) % 3:
            assert w.check(seq), seq
    big = top + 10_000  # jump far beyond a full turn: all blocks cleared
    assert w.accept(big) is ReplayVerdict.OK
    assert w.accept(big - 1) is ReplayVerdict.OK
    assert w.accept(big - 64) is ReplayVerdict.OK


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 600), max_size=200))
def test_window_matches_a_reference_model(seqs):
    window = 128
    w = SeqWindow(window)
    seen: set[int] = set()
    top = None
    for seq in seqs:
        if top is None or seq > top:
            expected = ReplayVerdict.OK
        elif seq <= top - window:
            expected = ReplayVerdict.TOO_OLD
        elif seq in seen:
            expected = ReplayVerdict.DUPLICATE
        else:
            expected = ReplayVerdict.OK
        assert w.accept(seq) is expected
        if expected is ReplayVerdict.OK:
            seen.add(seq)
            top = seq if top is None else max(top, seq)


def test_replay_window_boot_rules():
    r = ReplayWindow(128)
    assert r.accept(2, boot_id=100, seq=5) is ReplayVerdict.NEW_PEER
    assert r.accept(2, boot_id=100, seq=5) is ReplayVerdict.DUPLICATE
    assert r.accept(2, boot_id=100, seq=6) is ReplayVerdict.OK
    # other roles have their own window
    assert r.accept(1, boot_id=50, seq=5) is ReplayVerdict.NEW_PEER
    # new boot: low seqs are fresh again
    assert r.accept(2, boot_id=200, seq=1) is ReplayVerdict.RESTARTED
    assert r.newest_boot_id(2) == 200
    assert r.accept(2, boot_id=200, seq=2) is ReplayVerdict.OK
    # the previous life is gone for good, even with fresh-looking seqs
    assert r.accept(2, boot_id=100, seq=1000) is ReplayVerdict.OLD_BOOT
    assert not ReplayVerdict.OLD_BOOT.accepted
    # check() does not change state
    assert r.check(2, 200, 3) is ReplayVerdict.OK
    assert r.check(2, 200, 3) is ReplayVerdict.OK
