"""From a notebook cell to a result: start-up, first-result, rebuild and recompile latency.

Every row is a fresh Python process (so nothing is shared in memory), on the cores given by
`--cores` (default: all). "cold" runs with an empty persistent compilation cache (a new
directory), "warm" with the same directory again, so JAX's cache holds the programs. The
floor F is `import jax; jax.jit(lambda x: x + 1)(1.0)` in a fresh process, measured in the
same run; each row's target is stated against it.

Rows:
- import and `tlismni --help`;
- the seed's 3-D rigid pendulum, `rigid_pendulum()` then `simulate` 2 s at dt 1e-3, to the
  first result (cold, warm);
- the 8-element planar cable pendulum, 1 s at dt 1e-4 (cold, warm);
- building a model: `rigid_pendulum()` and a 3-D double pendulum, each the second build in
  its process (the first may compile what every build shares);
- in one process, after a first simulate: a second one with new dt and t1 (948 steps, in
  the bucket of the first run's 1000; then 1091 steps, in the next), one with new
  parameter values, one of a rebuilt model whose applied force is a fresh lambda (each
  reports its time against the same call repeated, and whether it compiled);
- the first gradient of the rigid pendulum (2 s at 1e-3: the multipliers' sum with respect
  to every leaf of the model, the README's example), cold;
- the compile time of the 8-element 3-D beam pendulum with the Newton outer loop (cold).

    python benchmarks/latency.py [--cores 0,1] [--repeat 1] [--out benchmarks/results]

Prints the table (markdown) and writes latency.json and latency.png under --out.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PRELUDE = """
import time, json, sys
_t0 = time.perf_counter()
def emit(**kw):
    print("RESULT " + json.dumps(kw), flush=True)
"""

FLOOR = PRELUDE + """
import jax
jax.jit(lambda x: x + 1)(1.0).block_until_ready()
emit(s=time.perf_counter() - _t0)
"""

IMPORT = PRELUDE + """
import tlismni_jax
emit(s=time.perf_counter() - _t0)
"""

RIGID = PRELUDE + """
import tlismni_jax as tj
model = tj.scenes.rigid_pendulum()
sol = tj.simulate(model, tj.TLISMNI(), 0.0, 2.0, 1e-3)
sol.q.block_until_ready()
emit(s=time.perf_counter() - _t0, z=float(sol.q[-1, 2]))
"""

CABLE = PRELUDE + """
import tlismni_jax as tj
model = tj.scenes.flexible_pendulum(n_elements=8, element="planar_cable")
sol = tj.simulate(model, tj.TLISMNI(), 0.0, 1.0, 1e-4)
sol.q.block_until_ready()
emit(s=time.perf_counter() - _t0, ok=bool(sol.succeeded))
"""

BUILD = PRELUDE + """
import numpy as np
import tlismni_jax as tj

def double():
    b = tj.ModelBuilder()
    g = b.ground
    l1 = b.add_body("l1", mass=1.0, inertia=np.diag([0.1, 0.1, 0.01]), position=(0, 0, -0.5))
    l2 = b.add_body("l2", mass=1.0, inertia=np.diag([0.1, 0.1, 0.01]), position=(0, 0, -1.5))
    b.add_revolute(g, l1, point=(0, 0, 0), axis=(0, 1, 0))
    b.add_revolute(l1, l2, point=(0, 0, -1.0), axis=(0, 1, 0))
    return b.build()

out = {}
for name, build in (("rigid_pendulum", tj.scenes.rigid_pendulum), ("double_pendulum", double)):
    t = time.perf_counter(); build(); first = time.perf_counter() - t
    t = time.perf_counter(); build(); second = time.perf_counter() - t
    out[name] = (first, second)
emit(**out)
"""

RECOMPILE = PRELUDE + """
import jax, jax.numpy as jnp, numpy as np, time
import tlismni_jax as tj
solver = tj.TLISMNI()

def timed(fn):
    t = time.perf_counter(); jax.block_until_ready(fn().q); return time.perf_counter() - t

def force_model(k):
    b = tj.ModelBuilder()
    g = b.ground
    body = b.add_body("bar", mass=1.0, inertia=np.diag([0.1, 0.1, 0.01]), position=(0, 0, -0.5))
    b.add_spherical(g, body, point=(0, 0, 0))
    b.add_force(body, lambda t, q, qd, p: jnp.array([k, 0.0, 0.0]))
    return b.build()

m = tj.scenes.rigid_pendulum()
first = timed(lambda: tj.simulate(m, solver, 0.0, 1.0, 1e-3))
same = timed(lambda: tj.simulate(m, solver, 0.0, 1.0, 1e-3))
# 1000 steps and 948 share a bucket (a scan of 1024); 1091 steps need the next one (1280).
in_bucket = timed(lambda: tj.simulate(m, solver, 0.0, 0.9, 0.95e-3))
new_bucket = timed(lambda: tj.simulate(m, solver, 0.0, 1.2, 1.1e-3))
m2 = tj.scenes.rigid_pendulum(density=7000.0, initial_angle=0.3)
new_params = timed(lambda: tj.simulate(m2, solver, 0.0, 1.0, 1e-3))
f1 = force_model(1.0)
force_first = timed(lambda: tj.simulate(f1, solver, 0.0, 1.0, 1e-3))
force_same = timed(lambda: tj.simulate(f1, solver, 0.0, 1.0, 1e-3))
f2 = force_model(2.0)
force_rebuilt = timed(lambda: tj.simulate(f2, solver, 0.0, 1.0, 1e-3))
emit(first=first, same=same, in_bucket=in_bucket, new_bucket=new_bucket, new_params=new_params,
     force_first=force_first, force_same=force_same, force_rebuilt=force_rebuilt)
"""

GRAD = PRELUDE + """
import equinox as eqx
import tlismni_jax as tj

model = tj.scenes.rigid_pendulum()
grads = eqx.filter_grad(lambda m: tj.simulate(m, None, 0.0, 2.0, 1e-3).lam.sum())(model)
emit(s=time.perf_counter() - _t0, grad=float(grads.bodies.mass[0]))
"""

BEAM = PRELUDE + """
import time
import tlismni_jax as tj
model = tj.scenes.flexible_pendulum(n_elements=8, element="beam")
solver = tj.TLISMNI(outer=tj.Newton())
t = time.perf_counter()
sol = tj.simulate(model, solver, 0.0, 2e-3, 1e-4); sol.q.block_until_ready()
first = time.perf_counter() - t
t = time.perf_counter()
sol = tj.simulate(model, solver, 0.0, 2e-3, 1e-4); sol.q.block_until_ready()
emit(compile=first - (time.perf_counter() - t), ok=bool(sol.succeeded))
"""


def run(code, cores, cache, env_extra=None):
    env = dict(os.environ, TLISMNI_JAX_CACHE=str(cache), JAX_ENABLE_X64="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.update(env_extra or {})
    cmd = [sys.executable, "-c", code]
    if cores:
        cmd = ["taskset", "-c", cores] + cmd
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark process failed:\n{proc.stderr[-3000:]}")
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return wall, json.loads(line[len("RESULT "):])


def help_time(cores):
    exe = Path(sys.executable).with_name("tlismni")
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "tlismni_jax.cli"]) + ["--help"]
    if cores:
        cmd = ["taskset", "-c", cores] + cmd
    t = time.perf_counter()
    subprocess.run(cmd, capture_output=True, check=True)
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cores", default="", help="taskset core list, e.g. 0,1 (default: all)")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    c = args.cores
    rows = []  # (what, seconds, target text, target seconds or None)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        floor = min(run(FLOOR, c, tmp / "floor")[0] for _ in range(3))
        rows.append(("floor F: import jax, one jit", floor, "", None))
        rows.append(("import tlismni_jax", run(IMPORT, c, tmp / "imp")[0], "", None))
        rows.append(("tlismni --help", help_time(c), "≤ 0.5 s", 0.5))
        for label, code, warm_t, cold_t in (("rigid pendulum, 2 s at 1e-3", RIGID, 1.5, 5.0),
                                            ("8-element cable, 1 s at 1e-4", CABLE, 2.0, 8.0)):
            cache = tmp / label.split()[0]
            cold = run(code, c, cache)[0]
            warm = run(code, c, cache)[0]
            rows.append((f"{label}, first result, cold", cold, f"≤ F + {cold_t:g} s",
                         floor + cold_t))
            rows.append((f"{label}, first result, warm", warm, f"≤ F + {warm_t:g} s",
                         floor + warm_t))
        _, b = run(BUILD, c, tmp / "build")
        for name, (first, second) in b.items():
            rows.append((f"build {name}, first in process", first, "", None))
            rows.append((f"build {name}, again", second, "≤ 0.3 s", 0.3))
        _, r = run(RECOMPILE, c, tmp / "recompile")
        rows.append(("simulate again, same call (run time)", r["same"], "", None))
        rows.append(("simulate, new dt and t1, same step bucket", r["in_bucket"],
                     "≈ run time (no compile)", None))
        rows.append(("simulate, new dt and t1, next step bucket", r["new_bucket"],
                     "≈ run time (no compile)", None))
        rows.append(("simulate, new parameter values", r["new_params"],
                     "≈ run time (no compile)", None))
        rows.append(("model with a lambda force, again", r["force_same"], "", None))
        rows.append(("rebuilt with a fresh lambda", r["force_rebuilt"],
                     "≈ run time, or a documented rule", None))
        rows.append(("first jax.grad, rigid pendulum, cold", run(GRAD, c, tmp / "grad")[0],
                     "≤ 20 s", 20.0))
        _, beam = run(BEAM, c, tmp / "beam")
        rows.append(("3-D beam (8 el.), Newton: compile", beam["compile"], "≤ 15 s", 15.0))
        recompile = r

    import jax

    print(f"latency, {time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores visible, "
          f"taskset {c or 'all'}, jax {jax.__version__}\n")  # fmt: skip
    print("| what | seconds | target | met |")
    print("|---|---|---|---|")
    for what, s, target, limit in rows:
        met = "" if limit is None else ("yes" if s <= limit else "no")
        print(f"| {what} | {s:.2f} | {target} | {met} |")
    (out / "latency.json").write_text(json.dumps(
        dict(rows=rows, recompile=recompile, floor=floor), indent=1))  # fmt: skip

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.35 * len(rows) + 1))
    names = [w for w, *_ in rows][::-1]
    ax.barh(names, [s for _, s, *_ in rows][::-1], color="C0")
    for i, (_, _, _, limit) in enumerate(rows[::-1]):
        if limit is not None:
            ax.plot([limit, limit], [i - 0.4, i + 0.4], "r-")
    ax.set(xscale="log", xlabel="seconds (red: target)")
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=120)


if __name__ == "__main__":
    main()
