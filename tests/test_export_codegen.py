"""The C build of an export as a CasADi user needs it: prefixed symbols, a chosen set of functions,
derivatives for NLP solvers, and an honest report of the approximation.

The NLP, the Jacobians and the two-library checks run in a separate Python process in which
``piml_casadi`` cannot be imported (casadi and numpy only), and in a C program built with the system
compiler against two exported libraries at once.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.testing import assert_allclose

from piml_casadi import ConfigError
from piml_casadi.cli import main
from piml_casadi.export import (
    C_EXCLUDED_BY_DEFAULT,
    DEFAULT_CFLAGS,
    NATIVE_CFLAGS,
    ApproximationWarning,
    CodegenConfig,
    compile_function,
    export_functions,
    write_export,
)
from piml_casadi.gp import GPdPHS, save_model

# A coarse grid, a short horizon and two samples: these tests are about the C build and its use in an
# NLP, not about the forecast's numbers (tests/test_export.py checks those), and they keep each
# compile to a few seconds.
GRID, HORIZON, SAMPLES = 10, 5, 2


@pytest.fixture(scope="module")
def model(small_string_model) -> GPdPHS:
    return small_string_model


@pytest.fixture(scope="module")
def exported(model):
    return export_functions(model, horizon=HORIZON, grid=GRID, samples=SAMPLES, seed=3)


@pytest.fixture(scope="module")
def other(model):
    """A second export (another horizon), built into a second library beside the first."""
    return export_functions(model, horizon=HORIZON - 1, grid=GRID, samples=SAMPLES, seed=4)


@pytest.fixture(scope="module")
def lib_a(exported, tmp_path_factory) -> Path:
    """deflection_at and forecast with first-order derivatives, prefix obsa."""
    out = tmp_path_factory.mktemp("a") / "exp"
    write_export(exported, out, codegen=CodegenConfig(prefix="obsa", functions=("deflection_at", "forecast"),
                                                      derivatives=1))
    return out


@pytest.fixture(scope="module")
def lib_b(other, tmp_path_factory) -> Path:
    """deflection_at of the other export with second-order derivatives, prefix obsb."""
    out = tmp_path_factory.mktemp("b") / "exp"
    write_export(other, out, codegen=CodegenConfig(prefix="obsb", functions=("deflection_at",), derivatives=2))
    return out


@pytest.fixture
def fake_cc(tmp_path) -> Path:
    """A stand-in compiler that writes the file after ``-o``: for checks of the generated C, not the library."""
    cc = tmp_path / "fakecc"
    cc.write_text('#!/bin/sh\nwhile [ $# -gt 0 ]; do\n  if [ "$1" = -o ]; then printf lib > "$2"; fi\n  shift\ndone\n')
    cc.chmod(0o755)
    return cc


def _codegen(directory: Path) -> dict:
    return json.loads((directory / "manifest.json").read_text())["codegen"]


def _mean_std(exported, seed=0):
    """A forecast's mean and std from a plausible state (small, smooth deflection)."""
    n = exported["forecast"].size1_in(0)
    x0 = 1e-2 * np.random.default_rng(seed).standard_normal(n)
    mean, std = (np.array(a) for a in exported["forecast"](x0, 0))
    return x0, mean, std


def _defined_functions(lib: Path) -> set[str]:
    """The CasADi functions a library exports (the code symbols S for which S_n_in is exported too), and all
    its exported code symbols (nm type T; the linker's own markers such as _end are not code)."""
    out = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True, text=True, check=True).stdout
    symbols = {parts[-1] for parts in map(str.split, out.splitlines()) if len(parts) == 3 and parts[1] == "T"}
    return {s[: -len("_n_in")] for s in symbols if s.endswith("_n_in")}, symbols


# ---------------------------------------------------------------------- what the C build holds
def test_default_build_leaves_out_the_point_functions_and_prefixes_every_symbol(exported, other, tmp_path, fake_cc):
    write_export(exported, tmp_path / "exp", codegen=True, compiler=str(fake_cc))
    cg = _codegen(tmp_path / "exp")
    expected = [n for n in exported.functions if n not in C_EXCLUDED_BY_DEFAULT]
    assert {"hamiltonian", "hamiltonian_var"} == set(C_EXCLUDED_BY_DEFAULT) and list(cg["functions"]) == expected
    prefix = cg["prefix"]
    assert cg["functions"] == {n: f"{prefix}_{n}" for n in expected}
    assert (cg["source"], cg["header"], cg["library"], cg["soname"]) == (
        f"{prefix}.c", f"{prefix}.h", f"lib{prefix}.so", f"lib{prefix}.so")
    source = (tmp_path / "exp" / cg["source"]).read_text()
    exported_syms = re.findall(r"^CASADI_SYMBOL_EXPORT [^(\n]*?(\w+)\(", source, re.M)
    assert exported_syms and all(s.startswith(prefix + "_") for s in exported_syms)
    assert "step" not in exported_syms and "hamiltonian" not in source
    # The default prefix is a hash of the manifest: the same export gives the same name, another export another.
    write_export(other, tmp_path / "other", codegen=True, compiler=str(fake_cc))
    write_export(exported, tmp_path / "again", codegen=True, compiler=str(fake_cc))
    assert _codegen(tmp_path / "other")["prefix"] != prefix == _codegen(tmp_path / "again")["prefix"]
    assert re.fullmatch(r"piml_[0-9a-f]{10}", prefix)


def test_functions_limit_the_c_symbols_and_the_library_has_its_soname(lib_a, lib_b):
    for directory, order in ((lib_a, 1), (lib_b, 2)):
        cg = _codegen(directory)
        functions, symbols = _defined_functions(directory / cg["library"])
        # exactly the chosen functions and the derivatives the manifest lists, nothing unprefixed
        assert functions == set(cg["functions"].values()) | set(cg["derivative_functions"])
        assert all(s.startswith((f"{cg['prefix']}_", "fwd1_", "adj1_")) for s in symbols)
        assert all(cg["prefix"] in s for s in symbols)
        assert cg["derivatives"] == order and len(cg["derivative_functions"]) == len(cg["functions"]) * (
            2 if order == 1 else 6)
        dyn = subprocess.run(["readelf", "-d", str(directory / cg["library"])], capture_output=True, text=True,
                             check=True).stdout
        assert f"Library soname: [{cg['library']}]" in dyn
    assert set(_codegen(lib_a)["functions"]) == {"deflection_at", "forecast"}
    assert set(_codegen(lib_b)["functions"]) == {"deflection_at"}


def test_split_build_puts_each_function_in_one_source_and_declares_all_in_one_header(exported, tmp_path, fake_cc):
    write_export(exported, tmp_path / "one", codegen=CodegenConfig(jobs=1), compiler=str(fake_cc))
    write_export(exported, tmp_path / "two", codegen=CodegenConfig(jobs=2), compiler=str(fake_cc))
    one, two = _codegen(tmp_path / "one"), _codegen(tmp_path / "two")
    assert one["sources"] == [one["source"]]
    assert two["sources"][0] == two["source"] and len(two["sources"]) == 2
    assert two["sources"][1] == f"{two['prefix']}_1.c"
    header = (tmp_path / "two" / two["header"]).read_text()
    for symbol in two["functions"].values():
        defined = [s for s in two["sources"] if re.search(rf"^CASADI_SYMBOL_EXPORT int {symbol}\(",
                                                           (tmp_path / "two" / s).read_text(), re.M)]
        assert len(defined) == 1, symbol  # in exactly one source
        assert re.search(rf"\bint {symbol}\(", header), symbol
    # only the listed files: no second header, no objects
    assert {p.name for p in (tmp_path / "two").iterdir() if p.suffix in (".c", ".h", ".o")} == {
        *two["sources"], two["header"]}


def test_compile_units_keep_functions_sharing_a_large_function_together():
    from piml_casadi.export._codegen import compile_units

    x = ca.SX.sym("x")
    big = ca.Function("big", [x], [sum(ca.sin(k * x) for k in range(1, 600))])  # > 1000 instructions
    small = ca.Function("small", [x], [x * x])
    X = ca.MX.sym("X")
    fs = {"a": ca.Function("a", [X], [big(X)]), "b": ca.Function("b", [X], [big(X) + small(X)]),
          "c": ca.Function("c", [X], [small(X)]), "d": ca.Function("d", [X], [2 * small(X)])}
    units = compile_units(fs, 2)
    assert len(units) == 2 and sorted(sum(units, [])) == ["a", "b", "c", "d"]
    assert any({"a", "b"} <= set(u) for u in units)  # they share `big`: generated once
    assert compile_units(fs, 1) == [["a", "b", "c", "d"]]
    assert len(compile_units({"c": fs["c"]}, 4)) == 1


@pytest.mark.parametrize("kwargs, match", [
    ({"prefix": ""}, "prefix"), ({"prefix": "1obs"}, "prefix"), ({"prefix": "obs-a"}, "prefix"),
    ({"prefix": "casadi_obs"}, "casadi"), ({"prefix": "x" * 41}, "prefix"), ({"functions": ()}, "functions"),
    ({"functions": ("rhs", "rhs")}, "twice"), ({"derivatives": 3}, "derivatives"), ({"derivatives": -1}, "derivatives"),
    ({"jacobians": 1}, "jacobians"), ({"jobs": 0}, "jobs"),
])
def test_bad_codegen_options_raise_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CodegenConfig(**kwargs)


def test_unknown_function_is_refused_before_anything_is_written(exported, tmp_path, fake_cc):
    with pytest.raises(ConfigError, match="'nope'.*choose from"):
        write_export(exported, tmp_path / "exp", codegen=CodegenConfig(functions=("rhs", "nope")),
                     compiler=str(fake_cc))
    assert list(tmp_path.iterdir()) == [fake_cc]


# ---------------------------------------------------------------------- in a process without the package
_CLIENT = textwrap.dedent('''
    import json, sys
    sys.modules["piml_casadi"] = None  # any import of the package fails: casadi and numpy only
    import casadi as ca
    import numpy as np

    a_dir, b_dir, inp, out = sys.argv[1:5]
    data = dict(np.load(inp))

    def external(d, name):
        cg = json.load(open(d + "/manifest.json"))["codegen"]
        return ca.external(cg["functions"][name], d + "/" + cg["library"])

    res = {}
    defl_a, fc_a, defl_b = external(a_dir, "deflection_at"), external(a_dir, "forecast"), external(b_dir, "deflection_at")
    loaded = {"a": ca.Function.load(a_dir + "/deflection_at.casadi"), "fc": ca.Function.load(a_dir + "/forecast.casadi"),
              "b": ca.Function.load(b_dir + "/deflection_at.casadi")}

    # Jacobians of the externals (assembled by CasADi from fwd1_/adj1_) and of the loaded functions.
    z, k = ca.MX.sym("z"), ca.MX.sym("k")
    A, B = ca.MX.sym("A", *data["mean"].shape), ca.MX.sym("B", *data["mean"].shape)
    x0 = ca.MX.sym("x0", data["x0"].size)
    for tag, f in (("ext", defl_a), ("casadi", loaded["a"])):
        J = ca.Function("J", [z, k, A, B], [ca.jacobian(ca.vertcat(*f(z, k, A, B, 0, 0)), ca.vertcat(z, k, ca.vec(A), ca.vec(B)))])
        res[f"jac_defl_{tag}"] = np.array(J(data["z"], data["k"], data["mean"], data["std"]))
    for tag, f in (("ext", fc_a), ("casadi", loaded["fc"])):
        J = ca.Function("J", [x0], [ca.jacobian(ca.vertcat(*[ca.vec(o) for o in f(x0, 0)]), x0)])
        res[f"jac_fc_{tag}"] = np.array(J(data["x0"]))

    def solve(build, hessian):
        """Robot point (zr, yr) wants to sit at (zr_goal, y_goal) but stays below the obstacle's lower band."""
        opti = ca.Opti()
        zr, yr = opti.variable(), opti.variable()
        s_mean, s_std = build(opti, zr)
        opti.minimize((zr - data["z_goal"]) ** 2 + (yr - data["y_goal"]) ** 2)
        opti.subject_to(yr <= s_mean - data["kappa"] * s_std - data["radius"])
        opti.subject_to(opti.bounded(0.02, zr, data["length"] - 0.02))
        opti.set_initial(zr, 0.5 * data["length"])
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "hessian_approximation": hessian})
        sol = opti.solve()
        return np.array([float(sol.stats()["success"]), sol.value(zr), sol.value(yr)])

    def via_forecast(opti, zr):
        # forecast on a parameter (the measured state) and deflection_at on the robot's position: both externals
        x = opti.parameter(data["x0"].size)
        opti.set_value(x, data["x0"])
        mean, std = fc_a(x, 0)
        return defl_a(zr, data["k"], mean, std, x, 0)[:2]

    res["opti_a"] = solve(via_forecast, "limited-memory")
    res["opti_b"] = solve(lambda opti, zr: defl_b(zr, data["k_b"], data["mean_b"], data["std_b"], 0, 0)[:2], "exact")
    # Both libraries in this one process, each with its own functions.
    res["both"] = np.concatenate([np.array(defl_a(data["z"], data["k"], data["mean"], data["std"], 0, 0)[2]).ravel(),
                                  np.array(defl_b(data["z"], data["k_b"], data["mean_b"], data["std_b"], 0, 0)[2]).ravel()])
    np.savez(out, **res)
''')


@pytest.fixture(scope="module")
def client(exported, other, lib_a, lib_b, model, tmp_path_factory):
    """Run the client once; return its inputs and outputs."""
    tmp = tmp_path_factory.mktemp("client")
    x0, mean, std = _mean_std(exported)
    _, mean_b, std_b = _mean_std(other, seed=1)
    length = model.pde(GRID).length
    data = {"x0": x0, "mean": mean, "std": std, "mean_b": mean_b, "std_b": std_b, "z": np.array(0.13),
            "k": np.array(float(HORIZON)), "k_b": np.array(2.5), "z_goal": np.array(0.3 * length),
            "y_goal": np.array(0.05), "kappa": np.array(2.0), "radius": np.array(0.01), "length": np.array(length)}
    np.savez(tmp / "in.npz", **data)
    (tmp / "client.py").write_text(_CLIENT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    res = subprocess.run([sys.executable, "-I", str(tmp / "client.py"), str(lib_a), str(lib_b), str(tmp / "in.npz"),
                          str(tmp / "out.npz")], capture_output=True, text=True, env=env, cwd=tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    return data, dict(np.load(tmp / "out.npz"))


def test_external_jacobians_equal_the_casadi_functions_jacobians(client):
    _, got = client
    for name in ("jac_defl", "jac_fc"):
        ext, ref = got[f"{name}_ext"], got[f"{name}_casadi"]
        assert ext.shape == ref.shape and np.nanmax(np.abs(ref)) > 0
        # Finite everywhere, the right end included (its deflection dz * sum(q) is conserved, so its
        # variance is exactly zero, and the square root is kept off zero).
        assert np.all(np.isfinite(ext)) and np.all(np.isfinite(ref))
        # The C evaluates the same derivative graph as CasADi's virtual machine (-O3, no fast-math): only
        # rounding differs, a few ulps of the largest entry per operation chain.
        assert_allclose(ext, ref, rtol=0, atol=1e-10 * np.nanmax(np.abs(ref)))


def test_opti_with_external_collision_constraint_solves_with_ipopt(client, exported, other):
    data, got = client
    for key, ex, k, mean, std in (("opti_a", exported, data["k"], data["mean"], data["std"]),
                                  ("opti_b", other, data["k_b"], data["mean_b"], data["std_b"])):
        success, zr, yr = got[key]
        assert success == 1.0
        s_mean, s_std = (float(a) for a in ex["deflection_at"](zr, k, mean, std, 0, 0)[:2])
        bound = s_mean - float(data["kappa"]) * s_std - float(data["radius"])
        # IPOPT stops when its scaled optimality error, constraint violation included, is below its default
        # tol = 1e-8; the problem is small and of unit scale, so 1e-7 in metres leaves margin.
        assert yr <= bound + 1e-7
        # The goal lies above the band, so the constraint is active at the optimum: the robot is at the band,
        # up to the interior-point slack (of the order of the final barrier parameter, far below 1e-6).
        assert float(data["y_goal"]) > bound and abs(yr - bound) < 1e-6


def test_two_prefixes_in_one_process_and_in_one_c_program(client, exported, other, lib_a, lib_b, tmp_path):
    data, got = client
    ref = np.concatenate([np.array(exported["deflection_at"](data["z"], data["k"], data["mean"], data["std"], 0, 0)[2]).ravel(),
                          np.array(other["deflection_at"](data["z"], data["k_b"], data["mean_b"], data["std_b"], 0, 0)[2]).ravel()])
    assert_allclose(got["both"], ref, rtol=1e-12, atol=1e-15)  # C vs CasADi VM: rounding only
    a, b = _codegen(lib_a), _codegen(lib_b)

    def carr(name, values):  # the matrices flattened column-major, as the manifest's memory_order says
        flat = np.asarray(values, float).ravel(order="F")
        return f"static const casadi_real {name}[] = {{{', '.join(repr(float(v)) for v in flat)}}};"

    main_c = textwrap.dedent('''
        #include <stdio.h>
        #include <stdlib.h>
        #include "%(ha)s"
        #include "%(hb)s"
        %(arrays)s
        #define CALL(F, Z, K, MEAN, STD) do { \\
            casadi_int n_arg, n_res, n_iw, n_w; \\
            F##_work(&n_arg, &n_res, &n_iw, &n_w); \\
            const casadi_real **arg = calloc(n_arg, sizeof *arg); \\
            casadi_real **res = calloc(n_res, sizeof *res); \\
            casadi_int *iw = malloc((n_iw + 1) * sizeof *iw); \\
            casadi_real *w = malloc((n_w + 1) * sizeof *w); \\
            casadi_real s_mean, s_std, point[3], z = Z, k = K; \\
            arg[0] = &z; arg[1] = &k; arg[2] = MEAN; arg[3] = STD; \\
            res[0] = &s_mean; res[1] = &s_std; res[2] = point; \\
            F##_incref(); \\
            int mem = F##_checkout(); \\
            if (F(arg, res, iw, w, mem)) return 1; \\
            F##_release(mem); \\
            F##_decref(); \\
            printf("%%.17g %%.17g %%.17g\\n", point[0], point[1], point[2]); \\
        } while (0)
        int main(void) {
            CALL(%(fa)s, %(z)r, %(k)r, mean_a, std_a);
            CALL(%(fb)s, %(z)r, %(kb)r, mean_b, std_b);
            return 0;
        }
    ''') % {"ha": a["header"], "hb": b["header"], "fa": a["functions"]["deflection_at"],
            "fb": b["functions"]["deflection_at"], "z": float(data["z"]), "k": float(data["k"]),
            "kb": float(data["k_b"]),
            "arrays": "\n".join([carr("mean_a", data["mean"]), carr("std_a", data["std"]),
                                 carr("mean_b", data["mean_b"]), carr("std_b", data["std_b"])])}
    (tmp_path / "main.c").write_text(main_c)
    exe = tmp_path / "main"
    build = subprocess.run(["gcc", "-O1", str(tmp_path / "main.c"), "-o", str(exe), f"-I{lib_a}", f"-I{lib_b}",
                            f"-L{lib_a}", f"-L{lib_b}", "-lobsa", "-lobsb", f"-Wl,-rpath,{lib_a}:{lib_b}", "-lm"],
                           capture_output=True, text=True)
    assert build.returncode == 0, build.stderr[-3000:]
    needed = subprocess.run(["readelf", "-d", str(exe)], capture_output=True, text=True, check=True).stdout
    assert "[libobsa.so]" in needed and "[libobsb.so]" in needed  # linked by their SONAMEs
    run = subprocess.run([str(exe)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    printed = np.array(run.stdout.split(), dtype=float)
    # printed with 17 digits (exact round trip); the program and the Python process call the same C
    assert_allclose(printed, got["both"], rtol=0, atol=0)


# ---------------------------------------------------------------------- honest export
def test_missed_tolerance_warns_and_is_in_the_manifest(model):
    with pytest.warns(ApproximationWarning, match="miss their tolerance.*cheb_max_degree"):
        ex = export_functions(model, horizon=2, grid=6, samples=2, cheb_max_degree=3, cheb_tol=1e-14)
    assert ex.manifest["forecast"]["approximation"]["met"] is False
    with warnings.catch_warnings():
        warnings.simplefilter("error", ApproximationWarning)  # met: no warning
        ex = export_functions(model, horizon=2, grid=6, samples=2)
    assert ex.manifest["forecast"]["approximation"]["met"] is True


def test_cli_reports_a_missed_tolerance_on_stderr_and_in_json(model, tmp_path, capsys):
    model_file = save_model(model, tmp_path / "model.npz")
    small = ["--grid", "6", "--horizon", "2", "--samples", "2", "--json"]
    miss = ["--cheb-max-degree", "3", "--cheb-tol", "1e-14"]  # a tolerance no degree-3 fit meets
    assert main(["export", str(model_file), "-o", str(tmp_path / "miss"), *small, *miss]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["approximation_met"] is False
    assert re.search(r"^piml-casadi export: warning: the Chebyshev samples .* miss their tolerance", cap.err, re.M)
    assert main(["export", str(model_file), "-o", str(tmp_path / "met"), *small]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["approximation_met"] is True and "warning" not in cap.err


def test_cli_codegen_options(model, tmp_path, capsys, fake_cc):
    model_file = save_model(model, tmp_path / "model.npz")
    small = ["--grid", "6", "--horizon", "2", "--samples", "2"]
    out = tmp_path / "c"
    assert main(["export", str(model_file), "-o", str(out), *small, "--codegen", "--compiler", str(fake_cc),
                 "--name", "obs", "--functions", "deflection_at,forecast", "--derivatives", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    cg = _codegen(out)
    assert cg["functions"] == {"deflection_at": "obs_deflection_at", "forecast": "obs_forecast"}
    assert cg["derivatives"] == 1 and "fwd1_obs_forecast" in cg["derivative_functions"]
    assert "libobs.so" in data["files"] and (out / "obs.h").is_file()
    assert main(["export", str(model_file), "-o", str(tmp_path / "nat"), *small, "--codegen", "--compiler", str(fake_cc),
                 "--functions", "forecast", "--native"]) == 0
    capsys.readouterr()
    assert _codegen(tmp_path / "nat")["flags"] == list(NATIVE_CFLAGS)
    assert _codegen(out)["flags"] == list(DEFAULT_CFLAGS)
    for argv, match in ((["--name", "obs"], "--name.*add --codegen"), (["--native"], "--native.*add --codegen"),
                        (["--codegen", "--compiler", str(fake_cc), "--name", "9x"], "`--name`"),
                        (["--codegen", "--compiler", str(fake_cc), "--functions", "nope"], "'nope'")):
        assert main(["export", str(model_file), "-o", str(tmp_path / "bad"), *small, *argv]) == 1
        assert re.search(match, capsys.readouterr().err)
        assert not (tmp_path / "bad").exists()


def test_native_build_gives_the_virtual_machines_values(exported, tmp_path):
    path = write_export(exported, tmp_path / "exp", codegen=CodegenConfig(functions=("forecast",)), cflags=NATIVE_CFLAGS)
    cg = json.loads(path.read_text())["codegen"]
    f = ca.external(cg["functions"]["forecast"], str(tmp_path / "exp" / cg["library"]))
    x0 = np.linspace(-0.02, 0.02, exported["forecast"].size1_in(0))
    # The processor's fused multiply-adds round differently from separate ones: the forecast's members
    # agree to rounding carried through the horizon, far below the 1e-9 m tested.
    for got, want in zip(f(x0, 0), exported["forecast"](x0, 0)):
        assert_allclose(np.array(got), np.array(want), rtol=1e-9, atol=1e-12)


def test_manifest_records_version_memory_order_and_a_description_per_function(exported, tmp_path):
    man = json.loads(write_export(exported, tmp_path / "exp").read_text())
    assert man["casadi_version"] == ca.__version__
    assert man["serialization"]["written_by"] == f"casadi {ca.__version__}"
    assert "column-major" in man["memory_order"]  # checked in use by the C program above (order="F")
    for name, spec in man["functions"].items():
        desc = spec["description"]
        assert desc and "\n" not in desc and len(desc) <= 200, name


def test_a_compiled_function_gives_the_virtual_machines_values_and_jacobians(exported, tmp_path):
    # The deflection query as machine code gives the same values, and its Jacobian function compiled the
    # same way the same Jacobian (the compiled library carries no derivatives of its own). Plain -O3 keeps
    # the virtual machine's operations (no fused multiply-adds): 1e-12 and 1e-10 of the largest value
    # are rounding.
    f = exported.functions["deflection_stage"]
    rng = np.random.default_rng(0)
    args = [rng.normal(size=f.size_in(i)) for i in range(f.n_in())]
    compiled = compile_function(f, cflags=DEFAULT_CFLAGS)
    assert compiled.name() == f.name() and compiled.name_in() == f.name_in() and compiled.name_out() == f.name_out()
    for a, b in zip(f(*args), compiled(*args)):
        scale = max(1.0, float(np.abs(np.asarray(a)).max()))
        assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12 * scale)
    jac = f.jacobian()
    jac_c = compile_function(jac)
    ins = args + [np.zeros(jac.size_in(i)) for i in range(len(args), jac.n_in())]
    for a, b in zip(jac(*ins), jac_c(*ins)):
        a, b = np.asarray(ca.DM(a)), np.asarray(ca.DM(b))
        assert_allclose(b, a, rtol=0, atol=1e-10 * max(1.0, float(np.abs(a).max())))


def test_compile_function_leaves_no_files_and_refuses_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    x = ca.SX.sym("x", 2)
    g = compile_function(ca.Function("g", [x], [ca.sin(x)]))
    assert_allclose(np.asarray(g([0.5, 1.0])).ravel(), np.sin([0.5, 1.0]), rtol=0, atol=1e-15)
    assert list(tmp_path.iterdir()) == []  # the sources, objects and library are gone; the library stays mapped
    with pytest.raises(ConfigError, match="casadi.Function"):
        compile_function("not a function")
    with pytest.raises(ConfigError, match="not found on PATH"):
        compile_function(ca.Function("g", [x], [x]), compiler="no-such-cc-here")
    with pytest.raises(ConfigError, match="C compilation with `false` failed.*was not compiled"):
        compile_function(ca.Function("g", [x], [x]), compiler="false")
    assert list(tmp_path.iterdir()) == []  # a failed build leaves nothing behind either
