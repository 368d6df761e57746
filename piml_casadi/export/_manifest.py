"""The manifest of an export: inputs, outputs, shapes, units, grid, model hash, graph sizes, approximation."""

from __future__ import annotations

import hashlib
import json

import casadi as ca
import numpy as np

from ..gp import GPdPHS
from ._config import MANIFEST_SCHEMA, MANIFEST_VERSION

__all__ = ["DESCRIPTIONS", "model_hash"]


def model_hash(model: GPdPHS) -> str:
    """SHA-256 of what defines the exported functions: centres, weights, hyperparameters, damping, force."""
    h = hashlib.sha256()
    for a in (model.mean_.centres, model.mean_.weights, np.asarray(model.lengthscales_), model.mean_.quadratic):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    h.update(json.dumps([model.sigma_f2_, model.c_, model.force_, model.length_, model.damping_]).encode())
    return h.hexdigest()


def _graph_size(f: ca.Function) -> dict[str, int]:
    return {"n_nodes": int(f.n_nodes()), "n_instructions": int(f.n_instructions())}


#: One line per exported function, written to the manifest beside its inputs and outputs.
DESCRIPTIONS = {
    "hamiltonian": "posterior-mean energy density h(p, q) and its gradient (e_p, e_q) at one point",
    "hamiltonian_var": "posterior variance of the energy density h at one point (p, q)",
    "energy": "total energy H(x) of a grid state: the density summed over the cells times dz",
    "rhs": "right-hand side dx/dt of the discretised port-Hamiltonian string (posterior mean)",
    "step": "one classical RK4 step of rhs over a given dt",
    "rollout": "deflections at the grid nodes over the horizon from x0, posterior-mean dynamics",
    "forecast": "mean and std of the deflections over the horizon from x0 (and its covariance factor), "
                "by the ensemble of sample densities",
    "deflection_at": "deflection mean, std, 3D world point and validity flag at position z (clamped to [0, L]) "
                     "and horizon step k (clamped to [0, N]; 0 is the state x0)",
    "deflection_stage": "deflection mean, std, 3D world points and validity flags at given positions from one "
                        "horizon column of forecast's mean and std (stage-wise OCP tools)",
    "estimate": "state x0 and covariance factor x0_chol from the last W observed frames and their mask, by the "
                "package's moving-horizon estimator",
}

_MEMORY_ORDER = ("column-major (CasADi's convention): a matrix input or output of shape (rows, cols) is the flat "
                 "array with element (i, j) at index i + j * rows, in the C arrays of the generated library as in "
                 "casadi.DM; from numpy pass np.asarray(a).ravel(order='F') or a Fortran-ordered array")


def _io_spec(name: str, f: ca.Function) -> dict:
    return {
        "description": DESCRIPTIONS.get(name, ""),
        "inputs": [{"name": f.name_in(i), "shape": list(f.size_in(i))} for i in range(f.n_in())],
        "outputs": [{"name": f.name_out(i), "shape": list(f.size_out(i))} for i in range(f.n_out())],
    }


_UNITS = {
    "p": "m/s (momentum density per unit mass density = velocity)", "q": "1 (strain ds/dz)",
    "h": "m^2/s^2 (energy density per unit mass density)", "var": "m^4/s^4", "H": "m^3/s^2",
    "x": "state (p at the N-2 interior nodes [m/s], then q on the N-1 cells [1])", "dt": "s", "z": "m",
    "s": "m", "mean": "m", "std": "m", "s_mean": "m", "s_std": "m", "point": "m (world coordinates)",
    "k": "horizon step (1..N; fractional values interpolate linearly in time)", "w": "model weights",
    "x0_chol": "lower Cholesky factor of the covariance of x0 (units of x; zero: x0 known)",
}


def _manifest(model, cfg, pde, fns, approx_info, inner_sizes, point_size, f_khg, rank) -> dict:
    sizes = {name: _graph_size(f) for name, f in fns.items()}
    # the SX work per point of the mean's gradient, summed over its blocks of centres
    sizes["mean_grad_point (SX, called per point by rhs)"] = point_size
    sizes.update({f"{k} (per ensemble member)": v for k, v in inner_sizes.items()})
    n_pts = 2 * (pde.grid - 1)
    sizes["rhs_sx_instructions_per_call"] = point_size["n_instructions"] * n_pts + int(fns["rhs"].n_instructions())
    functions = {name: _io_spec(name, f) for name, f in fns.items()}
    out = {
        "schema": MANIFEST_SCHEMA, "version": MANIFEST_VERSION,
        "casadi_version": ca.__version__,
        "serialization": {"written_by": f"casadi {ca.__version__}",
                          "readers": "the .casadi files: Function.load of this CasADi version or a newer one; "
                                     "an older one may refuse them (3.6.7 refuses files written by 3.8.2: 'Object "
                                     "written in version 9 but can only read version 1...6') and Function.save "
                                     "cannot write an older format, so acados_model.py and do_mpc_template.py, "
                                     "which load them, need it too. The generated C library links no CasADi "
                                     "library: casadi.external loads it in older versions as well (3.6.7 loads "
                                     "the C of a 3.8.2 export, with the same values, and with codegen "
                                     "derivatives the same Jacobians, in Opti and nlpsol). For .casadi files an "
                                     "older CasADi reads, export with that version installed (with 3.6.7 the "
                                     "files, the bundle and the C give the values 3.8.2's do)."},
        "memory_order": _MEMORY_ORDER,
        "model_hash": model_hash(model),
        "model": {"damping": model.damping_, "c": model.c_, "force": model.force_, "length": model.length_,
                  "sigma_f2": model.sigma_f2_, "lengthscales": list(model.lengthscales_),
                  "n_centres": int(model.mean_.centres.shape[0])},
        "grid": {"n_points": pde.grid, "length": pde.length, "dz": pde.dz, "z": pde.z.tolist(),
                 "state_layout": "x = (p at interior nodes 1..N-2, q on cells 0..N-2); s = [0, cumsum(q) dz]"},
        "horizon": {"steps": cfg.horizon, "dt": cfg.dt, "times": (cfg.dt * np.arange(1, cfg.horizon + 1)).tolist()},
        "integrator": "classical RK4, fixed step (step: dt given; rollout/forecast: horizon.dt)",
        "forecast": {"samples": cfg.samples, "seed": cfg.seed, "std": "population std over the ensemble (ddof=0)",
                     "columns": "column j is time (j+1) dt", "approximation": approx_info},
        "deflection_at": {"interpolation": "discrete sine series through the interior nodes (zero at the ends) "
                                           "in z, linear in the horizon step k",
                          "anchor": list(cfg.anchor), "angle": cfg.angle},
        "functions": functions, "units": _UNITS, "graph_sizes": sizes,
        "hamiltonian_var": {"form": "sigma_f2 - |R k_hg(p, q)|^2, R the triangular QR factor of L^-1 M",
                            "rank": int(rank)},
        "parametric": cfg.parametric,
    }
    if cfg.parametric:
        out["parameters"] = {"w": np.asarray(model.mean_.weights, float).ravel().tolist()}
    return out
