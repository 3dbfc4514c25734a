"""Source artefact: round trip, byte-for-byte reproducibility, and refusal of damaged files."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import zipfile

import numpy as np
import pytest

from tk_casadi.transfer.artifact import (
    ArtifactChecksumError,
    ArtifactFormatError,
    ArtifactMissingError,
    load_source,
    save_source,
)


@pytest.fixture()
def saved(tmp_path, tiny_source_log):
    save_source(tiny_source_log, tmp_path / "src", seed=0)
    return tmp_path / "src"


def _rewrite_manifest(directory, edit):
    """Edit the manifest and re-seal it (a consistent forgery, checksums recomputed)."""
    path = directory / "manifest.json"
    man = json.loads(path.read_text())
    man.pop("manifest_sha256")
    edit(man)
    canon = json.dumps(man, sort_keys=True, separators=(",", ":")).encode()
    man["manifest_sha256"] = hashlib.sha256(canon).hexdigest()
    path.write_text(json.dumps(man))


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_round_trip_keeps_every_field(saved, tiny_source_log, tiny_source):
    art = load_source(saved)
    X, Y = tiny_source_log.inputs_targets()
    np.testing.assert_array_equal(art.inputs, X)
    np.testing.assert_array_equal(art.targets, Y)
    np.testing.assert_array_equal(art.episode, [0] * 8 + [1] * 8)
    np.testing.assert_array_equal(art.episode_rewards, tiny_source_log.rewards)
    np.testing.assert_array_equal(art.log_hyp, tiny_source_log.model.log_hyp)
    np.testing.assert_array_equal(art.theta, tiny_source_log.theta)
    assert art.policy_class == "RBFPolicy" and art.n_basis == 4
    assert art.plant_name == "cartpole_symbolic" and art.plant_params["pole_mass"] == 0.5
    assert art.model_inputs == (0, 1, 3, 4, 5) and art.angle_indices == (2,)
    assert art.options() == tiny_source_log.options
    assert set(art.versions) >= {"tk_casadi", "casadi", "numpy"} and art.seed == 0
    pol = art.policy()
    assert pol.n_params == art.theta.size
    np.testing.assert_array_equal(pol.u_max, tiny_source_log.policy.u_max)
    x = art.inputs[3, :5]
    np.testing.assert_allclose(pol.action(art.theta, x),
                               tiny_source_log.policy.action(tiny_source_log.theta, x))
    with np.load(saved / "transitions.npz", allow_pickle=False) as npz:
        assert sorted(npz.files) == ["episode", "episode_rewards", "inputs", "targets"]


def test_the_same_run_gives_the_same_bytes(saved, tmp_path, tiny_source):
    save_source(tiny_source, tmp_path / "again")
    for name in ("manifest.json", "transitions.npz", "gp.npz", "policy.npz"):
        assert (saved / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name


def test_an_altered_byte_is_refused_naming_the_file(saved):
    path = saved / "gp.npz"
    data = bytearray(path.read_bytes())
    data[-30] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ArtifactChecksumError, match="gp.npz") as info:
        load_source(saved)
    assert info.value.path == path
    again = pickle.loads(pickle.dumps(info.value))  # crosses process boundaries intact
    assert type(again) is ArtifactChecksumError and str(again) == str(info.value)


@pytest.mark.parametrize("name", ["manifest.json", "transitions.npz", "gp.npz", "policy.npz"])
def test_a_missing_file_is_named(saved, name):
    (saved / name).unlink()
    with pytest.raises(ArtifactMissingError, match=name):
        load_source(saved)


def test_an_edited_manifest_is_refused(saved):
    path = saved / "manifest.json"
    path.write_text(path.read_text().replace('"pole_mass": 0.5', '"pole_mass": 5.0'))
    with pytest.raises(ArtifactChecksumError, match="manifest.json"):
        load_source(saved)
    path.write_text("{not json")
    with pytest.raises(ArtifactFormatError, match="manifest.json"):
        load_source(saved)


def test_a_replaced_file_is_refused_even_with_its_checksum(saved, tmp_path):
    """Another artefact's policy.npz: its checksum differs from the manifest's."""
    other = tmp_path / "other"
    shutil.copytree(saved, other)
    with np.load(other / "policy.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["theta"] = arrays["theta"] + 1.0
    np.savez(other / "policy.npz", **arrays)
    shutil.copy(other / "policy.npz", saved / "policy.npz")
    with pytest.raises(ArtifactChecksumError, match="policy.npz"):
        load_source(saved)


def test_pickled_objects_are_never_loaded(saved):
    """A forged artefact with a pickled object array and a matching checksum."""
    path = saved / "policy.npz"
    with zipfile.ZipFile(path, "w") as zf, zf.open("theta.npy", "w") as fh:
        np.lib.format.write_array(fh, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    _rewrite_manifest(saved, lambda m: m["files"].update({"policy.npz": _sha(path)}))
    with pytest.raises(ArtifactFormatError, match="policy.npz"):
        load_source(saved)


def test_ill_shaped_arrays_and_other_formats_are_refused(saved, tiny_source):
    path = saved / "gp.npz"
    np.savez(path, log_hyp=np.zeros((3, 3)))
    _rewrite_manifest(saved, lambda m: m["files"].update({"gp.npz": _sha(path)}))
    with pytest.raises(ArtifactFormatError, match="gp.npz.*log_hyp"):
        load_source(saved)
    _rewrite_manifest(saved, lambda m: m.update({"format_version": 99}))
    with pytest.raises(ArtifactFormatError, match="format_version"):
        load_source(saved)


def test_learner_options_round_trip_through_json_with_every_nested_option():
    """Every nested options class (gp, sparse_gp, search) and tuple field comes back as
    it was; an artefact written before a field existed gets the field's default."""
    import dataclasses
    import json

    import pytest

    from tk_casadi.errors import ArtifactFormatError
    from tk_casadi.gp import GPFitOptions, SparseGPFitOptions
    from tk_casadi.learner import LearnerOptions
    from tk_casadi.search import SearchOptions
    from tk_casadi.transfer.artifact import learner_options_from_dict

    opts = LearnerOptions(episodes=3, horizon_schedule=(10, 20, 30), max_full_points=120,
                          n_inducing=50, gp=GPFitOptions(max_iter=77),
                          sparse_gp=SparseGPFitOptions(max_iter=9),
                          search=SearchOptions(max_iter=11, random_starts=2))
    stored = json.loads(json.dumps(dataclasses.asdict(opts)))
    assert learner_options_from_dict(stored) == opts
    old = {k: v for k, v in stored.items() if k not in ("sparse_gp",)}
    back = learner_options_from_dict(old)
    assert back.sparse_gp == LearnerOptions().sparse_gp and back.n_inducing == 50
    with pytest.raises(ArtifactFormatError, match="unknown LearnerOptions fields"):
        learner_options_from_dict({**stored, "colour": "red"})
