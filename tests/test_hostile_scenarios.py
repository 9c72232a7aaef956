"""Hostile scenario files are refused quickly with a ValueError naming the file (issue 27, 5):
a 700-byte YAML billion-laughs file ran past 60 s then MemoryError; ``extends`` to /dev/zero
or /dev/urandom: MemoryError, to a FIFO: blocked forever, to a directory: IsADirectoryError;
a 300-character name: ENAMETOOLONG; integers above 1e308: OverflowError; invalid UTF-8 or
UTF-16: UnicodeDecodeError naming no file; 1500 nested tables or a self-referencing YAML
table: RecursionError."""

from __future__ import annotations

import os
import sys

import pytest

import formation_env
from formation_env.scenario import schema

yaml = pytest.importorskip("yaml")

LAUGHS = "\n".join(["a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"] + [
    f"{chr(98 + i)}: &{chr(98 + i)} [" + ", ".join([f"*{chr(97 + i)}"] * 9) + "]"
    for i in range(9)]) + "\ndt: *j\n"


def _write(tmp_path, name, content):
    path = tmp_path / name
    (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    return path


def _refused(scenario, *fragments):
    with pytest.raises(ValueError) as err:
        formation_env.load_scenario(scenario)
    msg = str(err.value)
    for f in fragments:
        assert f in msg, msg
    assert len(msg) < 600, msg
    return msg


def test_yaml_billion_laughs_is_refused_at_the_first_alias(tmp_path):
    assert len(LAUGHS) < 800
    path = _write(tmp_path, "laughs.yaml", LAUGHS)
    _refused(path, str(path), "line 2: YAML aliases (*a) are not allowed")


def test_a_self_referencing_yaml_table_is_refused(tmp_path):
    path = _write(tmp_path, "self.yaml", "model: &m\n  inner: *m\n")
    _refused(path, str(path), "YAML aliases")


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="POSIX devices")
@pytest.mark.parametrize("target", ["/dev/zero", "/dev/urandom", "/dev/null"])
def test_extends_to_a_device_is_refused_unread(tmp_path, target):
    path = _write(tmp_path, "dev.toml", f'extends = "{target}"\n')
    _refused(path, f"{path}: extends: ", "not a regular file")


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX FIFOs")
@pytest.mark.parametrize("name", ["pipe", "pipe.toml"])
def test_extends_to_a_fifo_does_not_block(tmp_path, name):
    os.mkfifo(tmp_path / name)
    path = _write(tmp_path, "fifo.toml", f'extends = "{tmp_path / name}"\n')
    _refused(path, f"{path}: extends: ", "not a regular file")
    _refused(tmp_path / name, "not a regular file")


def test_a_directory_is_refused(tmp_path):
    (tmp_path / "d.toml").mkdir()
    _refused(tmp_path / "d.toml", "a directory")
    path = _write(tmp_path, "dir.toml", f'extends = "{tmp_path}"\n')
    _refused(path, f"{path}: extends: ", "a directory")


@pytest.mark.parametrize("length", [300, 5000])
def test_an_over_long_name_is_refused(tmp_path, length):
    _refused("x" * length, "path too long")
    path = _write(tmp_path, "long.toml", f'extends = "{"y" * length}.toml"\n')
    _refused(path, f"{path}: extends: ", "path too long")


@pytest.mark.parametrize("text, where", [
    ("dt = 1" + "0" * 400 + "\n", "dt: integer out of range"),
    ("[model]\nmass = -1" + "0" * 330 + "\n", "model.mass: integer out of range"),
])
def test_huge_integers_are_refused_naming_the_key(tmp_path, text, where):
    path = _write(tmp_path, "big.toml", 'extends = "paper"\n' + text)
    _refused(path, str(path), where)


def test_a_huge_integer_override_is_refused():
    with pytest.raises(ValueError, match="dt: expected a number"):
        formation_env.load_scenario("paper", dt=10 ** 400)


@pytest.mark.parametrize("content", [b"dt = 0.02\n\xff\xfe\n", "dt = 0.02\n".encode("utf-16")])
def test_bad_encodings_name_the_file(tmp_path, content):
    path = _write(tmp_path, "enc.toml", content)
    _refused(path, str(path), "not UTF-8 text")


@pytest.mark.parametrize("suffix, text", [
    (".toml", "x = " + "[" * 1500 + "]" * 1500 + "\n"),
    (".toml", "x = " + "{a = " * 1500 + "1" + "}" * 1500 + "\n"),
    (".yaml", "x: " + "[" * 1500 + "]" * 1500 + "\n"),
    (".toml", "".join(f"[{'.'.join(['t'] * k)}]\n" for k in range(1, 40))),
])
def test_deep_nesting_is_refused(tmp_path, suffix, text):
    assert sys.getrecursionlimit() < 1500 * 3
    path = _write(tmp_path, "deep" + suffix, text)
    _refused(path, str(path), "nested deeper than 32 levels")


def test_a_huge_file_is_refused_unparsed(tmp_path):
    path = _write(tmp_path, "huge.toml", "# " + "x" * schema.MAX_FILE_BYTES + "\n")
    _refused(path, str(path), "larger than")


def test_error_messages_bound_the_bad_value(tmp_path):
    path = _write(tmp_path, "list.toml", 'extends = "paper"\ndt = [' + "1, " * 50000 + "1]\n")
    msg = _refused(path, "dt: expected a number")
    assert "..." in msg
