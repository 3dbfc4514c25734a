"""Source artefacts with malformed content: one ArtifactFormatError naming the file,
never a RecursionError or TypeError from deep inside NumPy or json."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from tk_casadi.transfer.artifact import ArtifactFormatError, load_source, save_source


@pytest.fixture()
def saved(tmp_path, tiny_source_log):
    save_source(tiny_source_log, tmp_path / "src", seed=0)
    return tmp_path / "src"


def _reseal(directory, edit):
    """Edit the manifest and recompute its own checksum (a consistent forgery)."""
    path = directory / "manifest.json"
    man = json.loads(path.read_text())
    man.pop("manifest_sha256")
    edit(man)
    canon = json.dumps(man, sort_keys=True, separators=(",", ":")).encode()
    man["manifest_sha256"] = hashlib.sha256(canon).hexdigest()
    path.write_text(json.dumps(man))


def _replace_array(directory, file, name, value):
    """Rewrite one array of an .npz and record the file's new checksum."""
    path = directory / file
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays[name] = value
    np.savez(path, **arrays)
    sha = hashlib.sha256(path.read_bytes()).hexdigest()
    _reseal(directory, lambda m: m["files"].update({file: sha}))


def test_a_deeply_nested_manifest_is_refused(saved):
    (saved / "manifest.json").write_text('{"format": ' + "[" * 100_000 + "]" * 100_000
                                         + "}")
    with pytest.raises(ArtifactFormatError, match="manifest.json.*nested"):
        load_source(saved)


@pytest.mark.parametrize("file, name", [
    ("transitions.npz", "episode_rewards"), ("transitions.npz", "inputs"),
    ("gp.npz", "log_hyp"), ("policy.npz", "theta")])
def test_arrays_stored_as_strings_are_refused(saved, file, name):
    with np.load(saved / file) as npz:
        value = npz[name]
    _replace_array(saved, file, name, value.astype(str))
    with pytest.raises(ArtifactFormatError, match=rf"{file}.*{name}.*numbers") as err:
        load_source(saved)
    assert err.value.path == saved / file


def test_complex_numbers_are_refused(saved):
    with np.load(saved / "transitions.npz") as npz:
        value = npz["episode_rewards"]
    _replace_array(saved, "transitions.npz", "episode_rewards", value + 1j)
    with pytest.raises(ArtifactFormatError, match="episode_rewards.*numbers"):
        load_source(saved)
