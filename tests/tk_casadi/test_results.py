"""Result files: strict JSON, configuration hashes, atomic writes, rejection of bad files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tk_casadi.errors import DataError
from tk_casadi.results import (
    config_hash,
    load_result,
    read_json,
    to_jsonable,
    write_json_atomic,
    write_result,
)

CONFIG = {"seed": 3, "episodes": 4, "plant": {"name": "cartpole", "pole_mass": 1.0}}


def test_round_trip_keeps_config_hash_versions_and_writes_null_for_nan(tmp_path):
    path = write_result(tmp_path / "r.json",
                        {"rewards": np.array([1.0, np.nan, np.inf]), "n": np.int64(3)},
                        CONFIG)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    record = json.loads(text)
    assert record["rewards"] == [1.0, None, None] and record["n"] == 3
    assert record["config"] == CONFIG and record["config_hash"] == config_hash(CONFIG)
    assert set(record["versions"]) >= {"tk_casadi", "casadi", "numpy", "machine", "cpu",
                                       "compiled"}
    # the build that rounded the numbers: -march=<target> (compiler) or pure MX
    assert record["versions"]["compiled"].startswith(("-march=", "pure MX"))
    assert load_result(path, CONFIG) == record
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]  # no temporary left behind


def test_hash_is_canonical_and_sensitive():
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": (1, 2), "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
    assert config_hash({"a": 1.0}) != config_hash({"a": 1.5})


@pytest.mark.parametrize("content, reason", [
    ("", "not a valid JSON"),
    ('{"config_hash": "x", "rew', "not a valid JSON"),            # truncated
    ('{"a": NaN}', "non-standard JSON number NaN"),               # bare NaN
    ('{"rewards": [1, 2]}', "no configuration hash"),
])
def test_bad_files_are_moved_aside_and_named(tmp_path, content, reason):
    path = tmp_path / "seed_0.json"
    path.write_text(content)
    said = []
    assert load_result(path, CONFIG, log=said.append) is None
    assert not path.exists() and (tmp_path / "seed_0.bad-1.json").read_text() == content
    assert reason in said[0] and "seed_0.bad-1.json" in said[0]


def test_a_file_of_another_configuration_is_not_reused(tmp_path):
    path = write_result(tmp_path / "seed_0.json", {"rewards": [1.0]}, {**CONFIG, "episodes": 1})
    said = []
    assert load_result(path, CONFIG, log=said.append) is None
    assert "another configuration" in said[0]
    # a second bad file does not overwrite the first one moved aside
    write_result(path, {"rewards": [2.0]}, {**CONFIG, "episodes": 2})
    assert load_result(path, CONFIG, log=said.append) is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seed_0.bad-1.json",
                                                          "seed_0.bad-2.json"]


def test_an_edited_configuration_is_caught_by_its_hash(tmp_path):
    path = write_result(tmp_path / "r.json", {"rewards": [1.0]}, CONFIG)
    record = json.loads(path.read_text())
    record["config"]["episodes"] = 99  # hash left as it was
    path.write_text(json.dumps(record))
    assert load_result(path, CONFIG, log=lambda s: None) is None


def test_validation_rejects_incomplete_records(tmp_path):
    path = write_result(tmp_path / "r.json", {"rewards": [1.0]}, CONFIG)

    def needs_four(record):
        if len(record["rewards"]) != 4:
            raise ValueError("expected 4 episodes")

    said = []
    assert load_result(path, CONFIG, validate=needs_four, log=said.append) is None
    assert "expected 4 episodes" in said[0]


def test_missing_file_is_none_without_a_message(tmp_path):
    said = []
    assert load_result(tmp_path / "nope.json", CONFIG, log=said.append) is None
    assert said == []


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_json_atomic(tmp_path / "r.json", {"ok": 1})
    with pytest.raises(DataError, match="cannot store"):
        write_json_atomic(path, {"bad": object()})
    assert read_json(path) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_write_is_fsynced_before_the_rename(tmp_path, monkeypatch):
    order = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (order.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (order.append("replace"),
                                                     real_replace(a, b))[1])
    write_json_atomic(tmp_path / "r.json", {"x": 1})
    assert order[:2] == ["fsync", "replace"]


def test_to_jsonable_rejects_what_json_cannot_hold():
    with pytest.raises(DataError):
        to_jsonable({1: "int key"})
    assert to_jsonable((np.float32(0.5), np.bool_(True), None)) == [0.5, True, None]


def test_a_reader_that_must_not_move_files_leaves_a_bad_one_in_place(tmp_path):
    path = write_result(tmp_path / "r.json", {"rewards": [1.0]}, {**CONFIG, "episodes": 1})
    before = path.read_bytes()
    said = []
    assert load_result(path, CONFIG, log=said.append, move_bad=False) is None
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"] and path.read_bytes() == before
    assert "another configuration" in said[0] and "left in place" in said[0]


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_results_and_artefacts_get_the_mode_of_ordinary_files(tmp_path, umask):
    """Result files and source artefacts honour the umask as ``open()`` does (0666 &
    ~umask): a group-shared study folder (umask 002) is writable by the group, a private
    one (077) stays private."""
    from tk_casadi.transfer.artifact import load_source, save_source, shipped_source

    source = load_source(shipped_source("cartpole_source"))
    old = os.umask(umask)
    try:
        with open(tmp_path / "ordinary.txt", "w") as fh:
            fh.write("x")
        write_json_atomic(tmp_path / "plain.json", {"x": 1})
        write_result(tmp_path / "result.json", {"x": 1}, CONFIG)
        save_source(source, tmp_path / "source")
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    assert (tmp_path / "ordinary.txt").stat().st_mode & 0o777 == want
    files = [tmp_path / "plain.json", tmp_path / "result.json",
             *sorted((tmp_path / "source").iterdir())]
    assert len(files) == 6
    assert {p.name: oct(p.stat().st_mode & 0o777) for p in files} == {
        p.name: oct(want) for p in files}
