"""ANCF element validation on a cantilever: static tip deflection against beam theory, bending
frequencies against the analytic values, and the quadrature and locking-remedy study.

    python benchmarks/ancf_cantilever.py [--quick] [--sections static frequencies quadrature]

The cantilever: L = 0.4 m, 0.02 × 0.02 m section, E = 2×10¹¹ N/m², ρ = 7800 kg/m³, node 0
clamped, a 1 N transverse tip load (small: the response is linear), no gravity. References:
Euler–Bernoulli δ = PL³/(3EI); Timoshenko δ = PL³/(3EI) + PL/(κGA) with κ = 5/6 for the
rectangle; clamped-free bending frequencies ω_n = (β_n L)² √(EI/(ρA L⁴)) with
β_n L = 1.8751, 4.6941, 7.8548 (Euler–Bernoulli), and the Timoshenko beam's (shear and rotary
inertia; κ = 1, the constant shear strain of the fully parameterized element) from a
converged 1-D Timoshenko finite element model (800 elements, NumPy).

Prints tables and writes benchmarks/results/ancf_cantilever.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

L, W, H, E, RHO, P = 0.4, 0.02, 0.02, 2e11, 7800.0, 1.0
BETA_L = np.array([1.8751040687, 4.6940911330, 7.8547574382])
OUT = Path(__file__).resolve().parent / "results"


def cantilever(element, n, nu, remedy=None, quadrature=None, load=True):
    dim = 2 if element.startswith("planar") else 3
    b = tj.ModelBuilder(dim=dim, gravity=[0.0] * dim)
    beam = b.add_beam("beam", n_elements=n, length=L, width=W, height=H, density=RHO, young=E,
                      poisson=nu, element=element, poisson_remedy=remedy,
                      quadrature=quadrature)  # fmt: skip
    b.add_node_clamp(beam, 0)
    if load:
        f = [0.0] * dim
        f[-1] = -P
        b.add_node_force(beam, -1, lambda t, q, qd, p: p, params=f)
    return b.build()


def theory(nu):
    I = W * H**3 / 12
    G = E / (2 * (1 + nu))
    eb = P * L**3 / (3 * E * I)
    return eb, eb + P * L / (5 / 6 * G * W * H)


def tip_deflection(model):
    q, _ = tj.static_equilibrium(model)
    return -float(tj.beam_position(model, q, 1.0)[-1])


def bending_frequencies(model, k=3):
    """The first k distinct bending frequencies: modes whose kinetic energy is mostly the
    transverse translation of the centreline (torsion, axial and cross-section modes are
    not), with the degenerate y/z pairs of the square section counted once."""
    omega, modes = tj.natural_frequencies(model)
    xi = np.linspace(0, 1, 41)
    mesh = model.meshes[0]
    rho_a = float(mesh.density * mesh.width * mesh.height)
    # centreline displacement of every mode at every xi (positions are linear in q)
    dr = jax.jit(lambda Q: jnp.stack([tj.beam_position(model, Q, x) for x in xi], axis=1))(
        jnp.asarray(modes.T))  # (modes, xi, d)
    frac = rho_a * L * np.trapezoid(np.sum(np.asarray(dr)[..., 1:] ** 2, axis=-1), xi, axis=1)
    out = []
    for w, f in zip(omega, frac, strict=True):
        if w > 1e-6 and f > 0.5 and (not out or w > out[-1] * (1 + 1e-6)):
            out.append(float(w))
        if len(out) == k:
            break
    return np.array(out)


def analytic_frequencies():
    I = W * H**3 / 12
    return BETA_L**2 * np.sqrt(E * I / (RHO * W * H * L**4))


def timoshenko_frequencies(nu, kappa=1.0, n_el=800, k=3):
    """Clamped-free Timoshenko beam frequencies: linear (w, θ) elements, one-point shear
    integration (no shear locking), consistent mass with rotary inertia ρI."""
    import scipy.linalg

    A, I, G, le = W * H, W * H**3 / 12, E / (2 * (1 + nu)), L / n_el
    n = 2 * (n_el + 1)
    K, M = np.zeros((n, n)), np.zeros((n, n))
    Kb = E * I / le * np.array([[0, 0, 0, 0], [0, 1, 0, -1], [0, 0, 0, 0], [0, -1, 0, 1]])
    B = np.array([-1 / le, -0.5, 1 / le, -0.5])  # w' − θ at the element centre
    Ke = Kb + kappa * G * A * le * np.outer(B, B)
    lump = np.array([[2, 1], [1, 2]]) * le / 6
    Me = np.zeros((4, 4))
    Me[np.ix_([0, 2], [0, 2])] = RHO * A * lump
    Me[np.ix_([1, 3], [1, 3])] = RHO * I * lump
    for e in range(n_el):
        idx = np.arange(2 * e, 2 * e + 4)
        K[np.ix_(idx, idx)] += Ke
        M[np.ix_(idx, idx)] += Me
    w2 = scipy.linalg.eigh(K[2:, 2:], M[2:, 2:], eigvals_only=True, subset_by_index=[0, k - 1])
    return np.sqrt(w2)


def force_time(model, reps=200):
    """Compile time and run time of one elastic-force evaluation (jit)."""
    f = jax.jit(lambda q: model.generalized_forces(0.0, q, jnp.zeros_like(q)))
    q = model.q0 * (1 + 1e-3)
    t = time.perf_counter()
    f(q).block_until_ready()
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(reps):
        out = f(q)
    out.block_until_ready()
    return compile_s, (time.perf_counter() - t) / reps


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer meshes (2, 8)")
    ap.add_argument("--sections", nargs="+", default=["static", "frequencies", "quadrature"])
    args = ap.parse_args()
    meshes = [2, 8] if args.quick else [2, 4, 8, 16, 32]
    OUT.mkdir(exist_ok=True)
    results = {"machine": f"{jax.devices()[0].platform}", "static": [], "frequencies": [],
               "quadrature": []}  # fmt: skip

    variants = [("cable", 0.3, None), ("planar_cable", 0.3, None),
                ("planar_beam", 0.0, "full"), ("planar_beam", 0.3, "full"),
                ("planar_beam", 0.3, "centerline"),
                ("beam", 0.0, "full"), ("beam", 0.3, "full"),
                ("beam", 0.3, "centerline")]  # fmt: skip
    if "static" in args.sections:
        print("Static tip deflection / Euler–Bernoulli (Timoshenko/EB in brackets)")
        print(f"{'element':<13}{'nu':>5} {'remedy':<11}" + "".join(f"{n:>9}" for n in meshes))
    for element, nu, remedy in (variants if "static" in args.sections else []):
        eb, timo = theory(nu)
        ratios = [tip_deflection(cantilever(element, n, nu, remedy)) / eb for n in meshes]
        results["static"].append(dict(element=element, nu=nu, remedy=remedy, n=meshes,
                                      ratio_eb=ratios, timoshenko_over_eb=timo / eb))  # fmt: skip
        print(f"{element:<13}{nu:>5} {str(remedy):<11}" + "".join(f"{r:9.5f}" for r in ratios)
              + f"   [{timo / eb:.5f}]")  # fmt: skip

    ref = analytic_frequencies()
    freq_cases = [("cable", 0.3, None), ("planar_cable", 0.3, None),
                  ("planar_beam", 0.3, "centerline"), ("beam", 0.0, "full"),
                  ("beam", 0.3, "centerline")]  # fmt: skip
    if "frequencies" not in args.sections:
        freq_cases = []
    else:
        print(f"\nBending frequencies, relative error vs Euler–Bernoulli {np.round(ref, 1)} rad/s"
              " [vs Timoshenko for the fully parameterized elements]")  # fmt: skip
    for element, nu, remedy in freq_cases:
        timo = timoshenko_frequencies(nu)
        for n in ([4, 8] if args.quick else [4, 8, 16, 32]):
            w = bending_frequencies(cantilever(element, n, nu, remedy, load=False))
            err = (w - ref[: len(w)]) / ref[: len(w)]
            err_t = (w - timo[: len(w)]) / timo[: len(w)]
            results["frequencies"].append(dict(
                element=element, nu=nu, remedy=remedy, n=n, omega=w.tolist(),
                rel_error=err.tolist(), rel_error_timoshenko=err_t.tolist()))  # fmt: skip
            line = f"{element:<13}{nu:>5} {str(remedy):<11} N={n:<3}"
            line += "".join(f"{e:+10.2e}" for e in err)
            if "beam" in element and "cable" not in element:
                line += "   [" + "".join(f"{e:+10.2e}" for e in err_t) + " ]"
            print(line)

    rules = [(3, 2, 2), (4, 2, 2), (5, 2, 2), (5, 3, 3), (6, 4, 4), (2, 1, 1), (3, 1, 1)]
    if "quadrature" in args.sections:
        print("\nQuadrature study, 3-D beam, ν = 0.3, 8 elements: tip/EB, bending frequency "
              "errors, force evaluation compile and run time")  # fmt: skip
    for remedy in (("centerline", "full") if "quadrature" in args.sections else ()):
        for rule in rules:
            try:
                ratio = tip_deflection(cantilever("beam", 8, 0.3, remedy, rule)) / theory(0.3)[0]
                w = bending_frequencies(cantilever("beam", 8, 0.3, remedy, rule, load=False))
                err = ((w - ref[: len(w)]) / ref[: len(w)]).tolist()
            except RuntimeError as e:  # singular stiffness: spurious zero-energy modes
                ratio, err = float("nan"), [str(e)[:40]]
            c, r = force_time(cantilever("beam", 8, 0.3, remedy, rule))
            results["quadrature"].append(dict(remedy=remedy, rule=rule, ratio_eb=ratio,
                                              freq_rel_error=err, force_compile_s=c,
                                              force_run_s=r))  # fmt: skip
            errs = "".join(f"{e:+10.2e}" if isinstance(e, float) else f" {e}" for e in err)
            print(f"{remedy:<11} {str(rule):<10} {ratio:9.5f} {errs}   {c:5.2f} s "
                  f"{r * 1e6:8.1f} µs")

    for element in (("cable", "planar_beam") if "quadrature" in args.sections else ()):
        for rule in ([(2,), (3,), (4,), (5,), (6,)] if element == "cable"
                     else [(3, 2), (4, 2), (5, 3), (6, 4)]):  # fmt: skip
            ratio = tip_deflection(cantilever(element, 8, 0.3, None, rule)) / theory(0.3)[0]
            c, r = force_time(cantilever(element, 8, 0.3, None, rule))
            results["quadrature"].append(dict(element=element, rule=rule, ratio_eb=ratio,
                                              force_compile_s=c, force_run_s=r))  # fmt: skip
            print(f"{element:<11} {str(rule):<10} {ratio:9.5f}   {c:5.2f} s {r * 1e6:8.1f} µs")

    tag = "_".join(args.sections)
    (OUT / f"ancf_cantilever_{tag}.json").write_text(json.dumps(results, indent=2, default=str))
    if results["static"]:
        _plot(results, meshes)
    print(f"wrote {OUT / f'ancf_cantilever_{tag}.json'}")


def _plot(results, meshes):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for row in results["static"]:
        label = f"{row['element']} ν={row['nu']}" + (f" {row['remedy']}" if row["remedy"] else "")
        ax.semilogx(row["n"], np.abs(1 - np.array(row["ratio_eb"])) + 1e-16, "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("elements")
    ax.set_ylabel("|1 − δ/δ_EB|")
    ax.set_title("Cantilever tip deflection vs Euler–Bernoulli (E = 2e11, L/h = 20)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "ancf_cantilever.png", dpi=130)


if __name__ == "__main__":
    main()
