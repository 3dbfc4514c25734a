"""Export of the GP model and policy: values, C code, round trips, refusals."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

import models
import tk_casadi
from tests.reference.numpy_rollout import np_reward, np_step
from tests.reference.pilco_moments import gp_moments_ref, gp_predict_ref
from tests.tk_casadi import rollout_cases as rc
from tk_casadi import export as ex
from tk_casadi.errors import (
    DataError,
    ExportChecksumError,
    ExportError,
    ExportFormatError,
    ExportMissingError,
    ExportVersionError,
    OptionError,
)
from tk_casadi.learner import LearningLog
from tk_casadi.rollout import DynamicsData, augmented_inputs, augmented_moments

ROOT = Path(__file__).resolve().parents[2]
NAMES = ("gp_predict", "gp_moments", "dynamics", "policy", "closed_loop_step")


@pytest.fixture(scope="module")
def plant():
    return models.load("cartpole_symbolic")


@pytest.fixture(scope="module")
def bundle(plant):
    policy = rc.rbf_policy()
    return ex.ExportBundle(ex.PlantInfo.from_plant(plant), rc.cartpole_model(), policy,
                           rc.rbf_theta(policy, 0, target_scale=0.5))


@pytest.fixture(scope="module")
def exported(bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    ex.export(bundle, out, ("casadi", "c"))
    return out


def _random_inputs(f: ca.Function, rng: np.random.Generator) -> list[np.ndarray]:
    """Random arguments of an exported Function; covariance inputs are random SPD."""
    args = []
    for i in range(f.n_in()):
        r, c = f.size_in(i)
        if r == c and r > 1:
            A = rng.standard_normal((r, r))
            args.append(0.02 * A @ A.T + 1e-3 * np.eye(r))
        else:
            args.append(rng.standard_normal((r, c)) * 0.5)
    return args


# --------------------------------------------------------------------- values
def test_functions_are_named_pure_mx_and_prefixed(bundle):
    fns = ex.build_functions(bundle)
    assert [f.name for f in fns] == [f"cartpole_symbolic_{n}" for n in NAMES]
    for f in fns:
        assert all(g.class_name() in ("MXFunction", "SXFunction")
                   for g in f.function.find_functions())
        assert list(f.function.name_in()) == [n for n, _ in f.inputs]
        assert all(meaning for _, meaning in f.inputs + f.outputs)


@pytest.mark.parametrize("name, prefix", [
    ("cart_pole_", "cart_pole"), ("cart__pole", "cart_pole"), ("_hidden", "hidden"),
    ("9lives", "p_9lives"), ("gymnasium:Pendulum-v1", "gymnasium_Pendulum_v1"),
    ("pendule-à-roue", "pendule_roue"), ("___", "p")])
def test_any_plant_name_gives_valid_function_names(bundle, tmp_path, name, prefix):
    """CasADi refuses names with consecutive underscores or without a leading letter
    (``cart_pole_`` + ``_policy``); the prefix is a valid C identifier and Function name."""
    b = ex.ExportBundle(dataclasses.replace(bundle.plant, name=name), bundle.model,
                        bundle.policy, bundle.theta)
    assert b.prefix == prefix
    ex.export(b, tmp_path, ("casadi",))
    loaded = ex.load(tmp_path)
    assert sorted(loaded.functions) == sorted(f"{prefix}_{n}" for n in NAMES)
    assert loaded.plant.name == name


def test_functions_match_independent_references(bundle, plant):
    """Each exported Function against the loop references of tests/reference."""
    fn = {f.name.removeprefix("cartpole_symbolic_"): f.function
          for f in ex.build_functions(bundle)}
    model, policy, theta = bundle.model, bundle.policy, bundle.theta
    X, Y, H = (np.asarray(a) for a in (model.inputs, model.targets, model.log_hyp))
    spec = bundle.plant.spec()
    rng = np.random.default_rng(3)
    for _ in range(3):
        xs = rng.standard_normal(4) * rc.TRAIN_STD
        u = rng.uniform(-1, 1, 1)
        z = np.concatenate([augmented_inputs(spec, xs)[0], u])
        mean, var = gp_predict_ref(X, Y, H, z)
        out = fn["gp_predict"](z)
        np.testing.assert_allclose(np.array(out[0]).ravel(), mean, atol=1e-10)
        np.testing.assert_allclose(np.array(out[1]).ravel(), var, atol=1e-10)
        out = fn["dynamics"](xs, u)
        np.testing.assert_allclose(np.array(out[0]).ravel(), xs + mean, atol=1e-10)
        np.testing.assert_allclose(np.array(out[1]).ravel(), var, atol=1e-10)
        np.testing.assert_allclose(
            np.array(fn["policy"](xs)).ravel(),
            rc.action_np(policy, theta, augmented_inputs(spec, xs))[0], atol=1e-10)
        A = rng.standard_normal((6, 6))
        s = 0.01 * A @ A.T
        M, S, V = gp_moments_ref(X, Y, H, z, s)
        out = fn["gp_moments"](z, s)
        for got, want in zip(out, (M, S, V), strict=True):
            np.testing.assert_allclose(np.array(got).reshape(np.shape(want)), want, atol=1e-9)
        m0, s0 = xs * 0.1, np.diag([0.01, 0.02, 0.01, 0.03])
        m1, s1 = np_step(DynamicsData.from_model(model), policy, spec, theta, m0, s0)
        ma, sa = augmented_moments(spec, m1, s1)
        out = fn["closed_loop_step"](m0, s0)
        np.testing.assert_allclose(np.array(out[0]).ravel(), m1, atol=1e-9)
        np.testing.assert_allclose(np.array(out[1]), s1, atol=1e-9)
        assert float(out[2]) == pytest.approx(
            np_reward(ma, sa, spec.reward_target, spec.reward_W), abs=1e-9)


def test_check_pure_refuses_the_compiled_routine(bundle):
    from tk_casadi.native.compiled import disabled
    from tk_casadi.rollout import build_step_function

    step = build_step_function(DynamicsData.from_model(bundle.model), bundle.policy,
                               bundle.plant.spec(), use_kernel=True)
    if disabled() or not step.find_functions():
        pytest.skip("compiled routine unavailable: nothing impure to refuse")
    with pytest.raises(ExportFormatError, match="pure MX"):
        ex.check_pure(step)


# ---------------------------------------------------------------------- C code
@pytest.fixture(scope="module")
def c_program(exported):
    """The example program built by the manifest's own build command, as shipped (-O2)."""
    if shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    manifest = json.loads((exported / "manifest.json").read_text())
    cdir = exported / manifest["c"]["build_directory"]
    assert manifest["c"]["build"].startswith("gcc -O2 ")
    subprocess.run(manifest["c"]["build"], shell=True, cwd=cdir, check=True,
                   capture_output=True)
    return cdir / "cartpole_symbolic_example"


def _c_tolerance(fun: ca.Function, args: list, n_sum: int) -> list[float]:
    """Per output: how far the C build may be from CasADi's own evaluation.

    ``10 x`` the rounding floor (the largest change of the output when the inputs move
    by a relative rounding error, 2e-16, over four draws: GP variances cancel large
    terms, so this floor reaches 1e-9 for S of the moments) plus ``n_sum eps |output|``,
    the worst-case bound of summing ``n_sum`` terms in another order (another compiler or
    CPU may reassociate or fuse the sums over the training points).
    """
    want = [np.array(w) for w in fun.call(args)]
    floor = [0.0] * len(want)
    for k in range(4):
        r = np.random.default_rng(100 + k)
        moved = [a * (1 + 2e-16 * r.standard_normal(np.shape(a))) for a in args]
        got = [np.array(w) for w in fun.call(moved)]
        floor = [max(f, float(np.max(np.abs(g - w)))) for f, g, w in
                 zip(floor, got, want, strict=True)]
    eps = np.finfo(float).eps
    return [10 * f + n_sum * eps * float(np.max(np.abs(w)))
            for f, w in zip(floor, want, strict=True)]


def test_generated_c_agrees_with_casadi_to_its_rounding_floor(bundle, c_program):
    """Every exported Function, built as the manifest says, against CasADi's evaluation
    (on the development machine, x86-64 with GCC, they agree to the last bit)."""
    rng = np.random.default_rng(11)
    for f in ex.build_functions(bundle):
        fun = f.function
        for _ in range(3):
            args = _random_inputs(fun, rng)
            text = " ".join(f"{v:.17g}" for a in args for v in np.ravel(a, order="F"))
            run = subprocess.run([str(c_program), f.name], input=text, text=True,
                                 capture_output=True, check=True)
            lines = run.stdout.strip().splitlines()
            want = fun.call(args)
            tol = _c_tolerance(fun, args, bundle.model.n_points)
            assert len(lines) == fun.n_out(), f.name
            for line, w, t in zip(lines, want, tol, strict=True):
                got = np.array(line.split(), dtype=float)
                np.testing.assert_allclose(got, np.array(ca.DM(w).nonzeros()), rtol=0,
                                           atol=t, err_msg=f.name)


def _printed(values: np.ndarray) -> float:
    """Half a unit in the last digit of ``%.6g``: how far a printed value may be off."""
    v = np.abs(np.asarray(values, float))
    return 0.5 * 10.0 ** (np.floor(np.log10(np.where(v > 0, v, 1e-300))) - 5)


def test_example_main_runs_the_policy_and_the_model_at_the_initial_state(bundle,
                                                                         c_program):
    """main.c prints the action and the predicted next state at the initial mean with
    %.6g: they are CasADi's to half a unit in the last printed digit (plus the C build's
    rounding tolerance)."""
    run = subprocess.run([str(c_program)], text=True, capture_output=True, check=True)
    lines = run.stdout.splitlines()
    fn = {f.name.removeprefix("cartpole_symbolic_"): f.function
          for f in ex.build_functions(bundle)}
    x0 = bundle.plant.initial_mean
    u = np.array(lines[1].split()[1:], dtype=float)
    want_u = np.array(fn["policy"](x0)).ravel()
    [tol_u] = _c_tolerance(fn["policy"], [x0], bundle.model.n_points)
    assert np.all(np.abs(u - want_u) <= _printed(want_u) + tol_u)
    assert lines[2].startswith("predicted next state")
    x1 = np.array(lines[2].split()[3:], dtype=float)
    want_x1 = np.array(fn["dynamics"](x0, want_u)[0]).ravel()
    tol_x1 = _c_tolerance(fn["dynamics"], [x0, want_u], bundle.model.n_points)[0]
    assert np.all(np.abs(x1 - want_x1) <= _printed(want_x1) + tol_x1)
    assert subprocess.run([str(c_program), "nope"], capture_output=True).returncode == 2


# ---------------------------------------------------------------- round trips
def test_casadi_round_trip_in_a_fresh_process(bundle, exported, tmp_path):
    rng = np.random.default_rng(5)
    fns = ex.build_functions(bundle)
    inputs = {f.name: _random_inputs(f.function, rng) for f in fns}
    np.savez(tmp_path / "inputs.npz",
             **{f"{k}__{i}": a for k, v in inputs.items() for i, a in enumerate(v)})
    script = textwrap.dedent(f"""
        import numpy as np
        from tk_casadi.export import load
        exp = load({str(exported)!r})
        data = np.load({str(tmp_path / "inputs.npz")!r})
        out = {{}}
        for name, f in exp.functions.items():
            args = [data[f"{{name}}__{{i}}"] for i in range(f.n_in())]
            for i, r in enumerate(f.call(args)):
                out[f"{{name}}__{{i}}"] = np.array(r)
        np.savez({str(tmp_path / "outputs.npz")!r}, **out)
    """)
    subprocess.run([sys.executable, "-c", script], check=True, cwd=ROOT)
    got = np.load(tmp_path / "outputs.npz")
    for f in fns:
        want = f.function.call(inputs[f.name])
        for i, w in enumerate(want):
            np.testing.assert_array_equal(got[f"{f.name}__{i}"], np.array(w))


def test_load_gives_named_functions_and_plant(exported, bundle):
    loaded = ex.load(exported)
    assert loaded["policy"] is loaded["cartpole_symbolic_policy"]
    assert loaded.plant.state_names == ("x", "x_dot", "theta", "theta_dot")
    assert loaded.plant.input_names == ("x", "x_dot", "theta_dot", "sin(theta)",
                                        "cos(theta)")
    m = loaded.manifest
    assert m["functions"]["cartpole_symbolic_gp_moments"]["outputs"][2]["shape"] == [6, 4]
    assert m["versions"]["casadi"] == ca.__version__
    assert m["source"] == {"kind": "python"}
    assert set(m["files"]) == {f"casadi/cartpole_symbolic_{n}.casadi" for n in NAMES} | {
        "c/cartpole_symbolic.c", "c/cartpole_symbolic.h", "c/main.c"}
    with pytest.raises(KeyError, match="no exported function"):
        loaded["nope"]


# ------------------------------------------------------------------- refusals
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _rewrite_manifest(folder: Path, edit) -> None:
    """Edit the manifest and re-seal it (a consistent manifest of other content)."""
    import hashlib

    path = folder / "manifest.json"
    m = json.loads(path.read_text())
    m.pop("manifest_sha256")
    edit(m)
    m["manifest_sha256"] = hashlib.sha256(
        json.dumps(m, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    path.write_text(json.dumps(m))


def test_tampered_file_is_refused_before_loading(exported, tmp_path):
    d = _copy(exported, tmp_path / "e")
    f = d / "casadi" / "cartpole_symbolic_policy.casadi"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(ExportChecksumError, match="cartpole_symbolic_policy.casadi") as err:
        ex.load(d)
    assert err.value.path == f


def test_missing_file_is_refused(exported, tmp_path):
    d = _copy(exported, tmp_path / "e")
    (d / "casadi" / "cartpole_symbolic_gp_moments.casadi").unlink()
    with pytest.raises(ExportMissingError, match="missing"):
        ex.load(d)
    shutil.rmtree(d / "casadi")
    (d / "manifest.json").unlink()
    with pytest.raises(ExportMissingError, match="manifest"):
        ex.verify(d)


def test_manifest_of_another_version_is_refused(exported, tmp_path):
    d = _copy(exported, tmp_path / "e")
    _rewrite_manifest(d, lambda m: m.update(format_version=ex.FORMAT_VERSION + 1))
    with pytest.raises(ExportVersionError, match="format_version"):
        ex.load(d)
    d = _copy(exported, tmp_path / "f")
    _rewrite_manifest(d, lambda m: m["versions"].update(casadi="2.4.3"))
    ex.verify(d)  # checksums and shapes are fine: only loading is refused
    with pytest.raises(ExportVersionError, match="CasADi 2.4.3"):
        ex.load(d)


def test_edited_or_inconsistent_manifest_is_refused(exported, tmp_path):
    d = _copy(exported, tmp_path / "e")
    m = json.loads((d / "manifest.json").read_text())
    m["plant"]["dt"] = 0.2  # edited without re-sealing
    (d / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ExportChecksumError, match="manifest_sha256"):
        ex.verify(d)

    def wrong_shape(m):
        m["functions"]["cartpole_symbolic_policy"]["inputs"][0]["shape"] = [5, 1]

    d = _copy(exported, tmp_path / "f")
    _rewrite_manifest(d, wrong_shape)
    with pytest.raises(ExportFormatError, match="do not fit the plant"):
        ex.verify(d)

    def swapped(m):  # the policy's entry names the dynamics file (its checksum is right)
        fns = m["functions"]
        fns["cartpole_symbolic_policy"]["file"] = fns["cartpole_symbolic_dynamics"]["file"]

    d = _copy(exported, tmp_path / "g")
    _rewrite_manifest(d, swapped)
    with pytest.raises(ExportFormatError, match="is not the manifest's"):
        ex.load(d)

    d = _copy(exported, tmp_path / "h")
    _rewrite_manifest(d, lambda m: m["files"].update({"../outside.txt": "0" * 64}))
    with pytest.raises(ExportFormatError, match="outside"):
        ex.verify(d)
    d = _copy(exported, tmp_path / "i")
    (d / "manifest.json").write_text("{not json")
    with pytest.raises(ExportFormatError, match="JSON"):
        ex.verify(d)
    assert issubclass(ExportFormatError, ExportError) and issubclass(ExportError, DataError)


def test_a_deeply_nested_manifest_is_refused_in_one_line(exported, bundle, tmp_path):
    d = _copy(exported, tmp_path / "e")
    (d / "manifest.json").write_text('{"format": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ExportFormatError, match="manifest.json.*nested"):
        ex.load(d)
    with pytest.raises(OptionError, match="holds no tk_casadi export"):
        ex.export(bundle, d, ("casadi",))


def _no_file(m):
    del m["functions"]["cartpole_symbolic_policy"]["file"]


def _list_file(m):
    m["functions"]["cartpole_symbolic_policy"]["file"] = ["casadi", "x.casadi"]


def _entry_not_object(m):
    m["functions"]["cartpole_symbolic_policy"] = "policy"


def _input_without_name(m):
    del m["functions"]["cartpole_symbolic_policy"]["inputs"][0]["name"]


def _files_not_strings(m):
    m["files"]["casadi/cartpole_symbolic_policy.casadi"] = 7


def _plant_params_list(m):
    m["plant"]["params"] = [1, 2]


@pytest.mark.parametrize("edit, message", [
    (_no_file, "cartpole_symbolic_policy: no 'file'"),
    (_list_file, "cartpole_symbolic_policy: 'file' must be a path string"),
    (_entry_not_object, "cartpole_symbolic_policy: malformed signature"),
    (_input_without_name, "cartpole_symbolic_policy: malformed signature"),
    (_files_not_strings, "checksum of 'casadi/cartpole_symbolic_policy.casadi'"),
    (_plant_params_list, "plant section"),
])
def test_a_malformed_manifest_entry_is_an_export_error(exported, tmp_path, edit, message):
    """Consistent (re-sealed) manifests with malformed entries: one ExportFormatError
    naming the manifest and the entry, never a KeyError or TypeError."""
    d = _copy(exported, tmp_path / "e")
    _rewrite_manifest(d, edit)
    with pytest.raises(ExportFormatError, match=re.escape(message)) as err:
        ex.load(d)
    assert err.value.path == d / "manifest.json"


def test_c_only_export_verifies_but_does_not_load(bundle, tmp_path):
    ex.export(bundle, tmp_path, ("c",))
    manifest = ex.verify(tmp_path)
    assert manifest["formats"] == ["c"] and not (tmp_path / "casadi").exists()
    with pytest.raises(ExportFormatError, match="format 'casadi'"):
        ex.load(tmp_path)
    with pytest.raises(OptionError, match="formats"):
        ex.export(bundle, tmp_path, ("matlab",))


def test_export_replaces_an_export_but_not_another_folder(bundle, tmp_path):
    ex.export(bundle, tmp_path / "e", ("c",))
    ex.export(bundle, tmp_path / "e", ("casadi",))  # an earlier export is replaced
    assert not (tmp_path / "e" / "c").exists()
    assert ex.load(tmp_path / "e").manifest["formats"] == ["casadi"]
    other = tmp_path / "mine"
    (other / "c").mkdir(parents=True)
    (other / "c" / "precious.c").write_text("int main(void) { return 0; }")
    with pytest.raises(OptionError, match="holds no tk_casadi export"):
        ex.export(bundle, other, ("c",))
    assert (other / "c" / "precious.c").is_file()


# ------------------------------------------------- partial writes, replacing exports
@pytest.fixture(scope="module")
def run_file(bundle, plant, tmp_path_factory):
    from tk_casadi.results import write_json_atomic

    path = tmp_path_factory.mktemp("run") / "run.json"
    return write_json_atomic(path, {"theta": bundle.theta.tolist(),
                                    **ex.run_record(_log(bundle), plant)})


_LIMITED = textwrap.dedent("""
    import resource, signal, sys
    # a write past the limit then fails with EFBIG instead of killing the process
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    limit = int(sys.argv[1])
    hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    from tk_casadi.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def _export_limited(limit: int, *args: str) -> subprocess.CompletedProcess:
    """``tk-casadi export ARGS`` in a process whose files may not grow beyond ``limit``."""
    return subprocess.run([sys.executable, "-c", _LIMITED, str(limit), "export", *args],
                          cwd=ROOT, capture_output=True, text=True)


def _siblings(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.parent.iterdir() if p.name != folder.name)


@pytest.mark.parametrize("limit, fmt, cut", [
    (150 * 1024, "casadi", "casadi/cartpole_symbolic_gp_predict.casadi"),  # ulimit -f 150
    (400 * 1024, "c", "c/cartpole_symbolic.c"),    # CasADi's code generator: no error
])
def test_a_file_written_in_part_fails_the_export(run_file, tmp_path, limit, fmt, cut):
    """With a file-size limit (``ulimit -f``) the writers are cut short: the export fails
    in one line naming the file, and writes no manifest of the cut files."""
    out = tmp_path / "new" / "e"
    res = _export_limited(limit, str(run_file), "--format", fmt, "--out", str(out))
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tk-casadi: error:"), res.stderr
    assert str(out / cut) in lines[0]
    assert not out.exists() and _siblings(out) == []


@pytest.mark.parametrize("limit, fmt", [(150 * 1024, "casadi"), (400 * 1024, "c")])
def test_a_failed_re_export_keeps_the_earlier_export(bundle, run_file, tmp_path, limit,
                                                     fmt):
    out = tmp_path / "e"
    ex.export(bundle, out, ("casadi", "c"))
    before = {p.relative_to(out).as_posix(): p.read_bytes()
              for p in out.rglob("*") if p.is_file()}
    res = _export_limited(limit, str(run_file), "--format", fmt, "--out", str(out))
    assert res.returncode == 2, res.stdout + res.stderr
    after = {p.relative_to(out).as_posix(): p.read_bytes()
             for p in out.rglob("*") if p.is_file()}
    assert after == before and _siblings(out) == []
    assert ex.load(out).manifest["source"] == {"kind": "python"}
    assert subprocess.run([sys.executable, "-m", "tk_casadi.cli", "export", str(run_file),
                           "--format", fmt, "--out", str(out)], cwd=ROOT).returncode == 0
    assert ex.verify(out)["source"]["kind"] == "run" and _siblings(out) == []


@pytest.mark.parametrize("back_too", [False, True])
def test_a_failed_rename_into_place_puts_the_earlier_export_back(bundle, tmp_path,
                                                                 monkeypatch, back_too):
    """Moving the new casadi/ in fails (after c/ was moved): the earlier export is put
    back; if putting it back fails too, the message says where it is."""
    import errno
    import os

    out = tmp_path / "e"
    ex.export(bundle, out, ("casadi", "c"))

    def files(folder):
        return {p.relative_to(folder).as_posix(): p.read_bytes()
                for p in folder.rglob("*") if p.is_file()}

    before = files(out)
    rename = os.rename

    def failing(src, dst):
        if Path(dst) == out / "casadi" and (back_too or ".export-" in str(src)):
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        rename(src, dst)

    monkeypatch.setattr(os, "rename", failing)
    with pytest.raises(ExportError) as err:
        ex.export(bundle, out, ("casadi",))
    monkeypatch.undo()
    if not back_too:
        assert "earlier export is unchanged" in str(err.value)
        assert files(out) == before and _siblings(out) == []
        ex.load(out)
    else:
        [old] = _siblings(out)
        assert old.startswith(".e.old-") and f"casadi: they are in {tmp_path / old}" in str(
            err.value)
        assert {**files(out), **files(tmp_path / old)} == before
        with pytest.raises(ExportMissingError):
            ex.load(out)


def test_a_symlinked_subfolder_is_refused_before_anything_is_deleted(bundle, tmp_path):
    out = tmp_path / "e"
    ex.export(bundle, out, ("casadi",))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "precious.c").write_text("int main(void) { return 0; }")
    (out / "c").symlink_to(elsewhere, target_is_directory=True)
    manifest = (out / "manifest.json").read_bytes()
    with pytest.raises(OptionError, match="symbolic link"):
        ex.export(bundle, out, ("c",))
    assert (out / "manifest.json").read_bytes() == manifest
    assert (elsewhere / "precious.c").is_file() and (out / "c").is_symlink()
    ex.load(out)
    assert _siblings(out) == ["elsewhere"]


def test_re_export_keeps_other_files_and_follows_a_linked_folder(bundle, tmp_path):
    real = tmp_path / "real"
    ex.export(bundle, real, ("c",))
    (real / "NOTES.txt").write_text("mine")
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    ex.export(bundle, link, ("casadi",))
    assert link.is_symlink() and (real / "NOTES.txt").read_text() == "mine"
    assert not (real / "c").exists() and ex.load(real).manifest["formats"] == ["casadi"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "real"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(OptionError, match="not a folder"):
        ex.export(bundle, tmp_path / "file", ("casadi",))


def test_written_files_are_casadis_own_and_round_trip(bundle, exported, tmp_path):
    """The .casadi files hold the very bytes ``Function.save`` writes."""
    for f in ex.build_functions(bundle):
        f.function.save(str(tmp_path / "x.casadi"))
        assert ((exported / "casadi" / f"{f.name}.casadi").read_bytes()
                == (tmp_path / "x.casadi").read_bytes())


def test_c_completeness_check_refuses_every_truncation(bundle, exported):
    """Every cut of the generated C source or header is refused: the check that catches
    CasADi's code generator writing a file in part (it reports nothing)."""
    fns = ex.build_functions(bundle)
    cg = ca.CodeGenerator("cartpole_symbolic.c", {"with_header": True})
    for f in fns:
        cg.add(f.function)
    body = cg.dump()
    names = [f.name for f in fns]
    source = (exported / "c" / "cartpole_symbolic.c").read_text()
    header = (exported / "c" / "cartpole_symbolic.h").read_text()
    assert ex._c_source_problem(source, body) is None
    assert ex._c_header_problem(header, names) is None
    rng = np.random.default_rng(0)
    cuts = sorted(set(range(len(source) - 400, len(source)))
                  | set(range(0, 400)) | set(rng.integers(0, len(source), 200).tolist()))
    for k in cuts:
        assert ex._c_source_problem(source[:k], body) is not None, k
    for k in range(len(header)):
        assert ex._c_header_problem(header[:k], names) is not None, k


# ------------------------------------------------------------- sources of data
def _log(bundle) -> LearningLog:
    return LearningLog(plant_name="cartpole_symbolic", records=[], policy=bundle.policy,
                       theta=bundle.theta, model=bundle.model, spec=bundle.plant.spec(40))


def test_run_file_round_trip_rebuilds_the_same_model(bundle, plant, tmp_path):
    from tk_casadi.results import write_json_atomic

    record = ex.run_record(_log(bundle), plant)
    path = write_json_atomic(tmp_path / "run.json",
                             {"theta": bundle.theta.tolist(), "seed": 7, **record})
    again = ex.read_run(path)
    np.testing.assert_array_equal(again.model.inputs, bundle.model.inputs)
    np.testing.assert_array_equal(again.model.log_hyp, bundle.model.log_hyp)
    np.testing.assert_array_equal(again.theta, bundle.theta)
    assert again.source["kind"] == "run" and again.source["seed"] == 7
    assert len(again.source["sha256"]) == 64
    x = np.array([0.1, -0.2, 0.3, 0.4])
    for a, b in zip(ex.build_functions(again), ex.build_functions(bundle), strict=True):
        if a.name.endswith("_policy"):
            assert float(a.function(x)) == float(b.function(x))
    write_json_atomic(tmp_path / "old.json", {"theta": [0.0]})
    with pytest.raises(DataError, match="lacks"):
        ex.read_run(tmp_path / "old.json")
    bad = dict(record, model=dict(record["model"], log_hyp=[[1.0]]))
    write_json_atomic(tmp_path / "bad.json", {"theta": bundle.theta.tolist(), **bad})
    with pytest.raises(DataError, match="bad.json"):
        ex.read_run(tmp_path / "bad.json")


def test_run_file_round_trip_keeps_the_rows_noise(bundle, plant, tmp_path):
    """A run whose last model weighted its rows (``tk_*_weighted``) is rebuilt with the
    same per-row noise, hence the same posterior; without it the weights would differ."""
    from tk_casadi.gp import GPModel
    from tk_casadi.results import write_json_atomic

    m = bundle.model
    R = np.linspace(0.0, 0.3, m.n_points)[:, None] * np.ones((1, m.output_dim))
    weighted = GPModel.from_data(m.inputs, m.targets, m.log_hyp, row_noise=R)
    log = dataclasses.replace(_log(bundle), model=weighted)
    record = ex.run_record(log, plant)
    assert np.array_equal(record["model"]["row_noise"], R)
    path = write_json_atomic(tmp_path / "run.json", {"theta": bundle.theta.tolist(), **record})
    again = ex.read_run(path)
    np.testing.assert_array_equal(again.model.row_noise, R)
    np.testing.assert_array_equal(again.model.posterior.beta, weighted.posterior.beta)
    assert not np.allclose(again.model.posterior.beta, m.posterior.beta)
    assert "row_noise" not in ex.run_record(_log(bundle), plant)["model"]


def test_a_deeply_nested_run_file_is_refused_in_one_line(tmp_path, capsys):
    from tk_casadi.cli import main

    run = tmp_path / "run.json"
    run.write_text('{"plant_info": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(DataError, match="run.json.*nested"):
        ex.read_run(run)
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nested" in err[0]


def test_bundle_checks_sizes(bundle):
    with pytest.raises(DataError, match="theta"):
        ex.ExportBundle(bundle.plant, bundle.model, bundle.policy, bundle.theta[:-1])
    wide = rc.RBFPolicy.for_bounds(6, [-1.0], [1.0], n_basis=2)
    with pytest.raises(DataError, match="policy maps 6 inputs"):
        ex.ExportBundle(bundle.plant, bundle.model, wide, np.zeros(wide.n_params))


def test_from_source_artifact_uses_all_transitions(bundle, plant):
    m = bundle.model
    art = SimpleNamespace(inputs=m.inputs, targets=m.targets, log_hyp=m.log_hyp,
                          theta=bundle.theta, model_inputs=(0, 1, 3, 4, 5),
                          plant_name="cartpole_symbolic", policy=lambda: bundle.policy)
    b = ex.ExportBundle.from_source_artifact(art, plant)
    assert b.source == {"kind": "source-artefact"}
    np.testing.assert_array_equal(b.model.posterior.beta, m.posterior.beta)
    with pytest.raises(DataError, match="plant"):
        ex.ExportBundle.from_source_artifact(
            SimpleNamespace(**{**vars(art), "plant_name": "cartpole"}), plant)


def test_cli_export_of_a_learn_run(tmp_path, capsys):
    from tk_casadi.cli import main

    run = tmp_path / "run.json"
    assert main(["learn", "--plant", "cartpole_symbolic", "--episodes", "1", "--basis", "3",
                 "--horizon", "5", "--max-iter", "2", "--out", str(run)]) == 0
    rec = json.loads(run.read_text())
    assert {"plant_info", "model", "policy"} <= set(rec)
    assert len(rec["model"]["inputs"]) == 40  # the random episode the model was fitted on
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 0
    loaded = ex.load(tmp_path / "e")
    assert loaded.manifest["source"]["path"] == str(run.resolve())
    assert "cartpole_symbolic_policy" in capsys.readouterr().out
    assert main(["export", str(tmp_path / "none.json"), "--out", str(tmp_path / "f")]) == 2
    assert "neither a result file nor a folder" in capsys.readouterr().err
    try:
        import tk_casadi.transfer  # noqa: F401
    except ImportError:  # a folder is a source artefact, which needs the transfer package
        assert main(["export", str(tmp_path / "e"), "--out", str(tmp_path / "g")]) == 2
        assert "tk_casadi.transfer" in capsys.readouterr().err


def test_cli_export_of_a_folder_reads_it_with_the_transfer_package(bundle, tmp_path,
                                                                  monkeypatch):
    """The CLI path for source artefacts, with a stand-in for ``tk_casadi.transfer``."""
    import types

    from tk_casadi.cli import main

    m = bundle.model
    art = SimpleNamespace(inputs=m.inputs, targets=m.targets, log_hyp=m.log_hyp,
                          theta=bundle.theta, model_inputs=(0, 1, 3, 4, 5),
                          plant_name="cartpole_symbolic", plant_params={"pole_mass": 0.5},
                          policy=lambda: bundle.policy)
    seen = []
    fake = types.ModuleType("tk_casadi.transfer")
    fake.load_source = lambda path: seen.append(Path(path)) or art
    monkeypatch.setitem(sys.modules, "tk_casadi.transfer", fake)
    folder = tmp_path / "artefact"
    folder.mkdir()
    (folder / "manifest.json").write_text("{}")
    assert main(["export", str(folder), "--out", str(tmp_path / "e")]) == 0
    assert seen == [folder]
    source = ex.load(tmp_path / "e").manifest["source"]
    assert source["kind"] == "source-artefact" and source["path"] == str(folder.resolve())
    assert len(source["manifest_file_sha256"]) == 64


def test_cli_export_of_a_source_artefact(tmp_path):
    pytest.importorskip("tk_casadi.transfer")
    folder = Path(tk_casadi.__file__).parent / "data" / "cartpole_source"
    if not folder.is_dir():
        pytest.skip("no shipped source artefact")
    from tk_casadi.cli import main

    assert main(["export", str(folder), "--format", "casadi", "--out", str(tmp_path)]) == 0
    loaded = ex.load(tmp_path)
    assert loaded.manifest["source"]["kind"] == "source-artefact"
    assert loaded.manifest["model"]["n_points"] > 0
