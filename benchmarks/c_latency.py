"""Row ``c_latency`` of benchmarks/run.py: the exported C controller (formatrix export-c) per call.

The 6-robot paper teams' C (``fx.generate_c``) is compiled with ``cc -std=c99 -O2`` together with a
small timing harness that calls the team function 1e5 times (the measured state nudged each call, so
that nothing can be hoisted out of the loop; the function sits in its own translation unit, so it
is not inlined), 7 times; the minimum per call is reported, beside the JAX controller
(``fx.make_torque_law``, AOT-compiled), the numpy one and the C law called from Python through
ctypes (``fx.controller(..., engine="c")``'s law) in the same run, alternated.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time

import numpy as np

import formatrix as fx

CALLS = 100_000
REPEATS = 7

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "{p}.h"

int main(void)
{{
    double r[{nd}] = {{{r}}}, v[{nd}] = {{{v}}}, phi[{n}] = {{{phi}}}, w[{n}] = {{{w}}}, u[{nk}];
    double sink = 0.0;
    int rep, i, k;
    for (rep = 0; rep < {repeats}; rep++) {{
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (i = 0; i < {calls}; i++) {{
            r[0] += 1e-12;
            {p}_team_commands(1.3 + 1e-9 * i, r, v, phi, w, u);
            sink += u[0];
        }}
        clock_gettime(CLOCK_MONOTONIC, &b);
        printf("ns %.3f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / {calls});
    }}
    r[0] = {r0};
    {p}_team_commands(1.3, r, v, phi, w, u);
    for (k = 0; k < {nk}; k++) printf("u %.17g\n", u[k]);
    printf("sink %g\n", sink);
    return 0;
}}
"""


def _list(a):
    return ", ".join(repr(float(x)) for x in np.ravel(a))


def c_timing(sc, folder):
    """Per-call time [s] of the exported team function (minimum of REPEATS x CALLS) and its commands at the start."""
    cl = sc.problem.closed_loop
    r, v, phi, w, _ = cl.layout.unpack(sc.problem.y0())
    w = w + 0.1      # turning robots: every term of the law at work
    code = fx.export_c(sc, folder)
    p = code.prefix
    with open(os.path.join(folder, "harness.c"), "w") as fh:
        fh.write(HARNESS.format(p=p, n=code.n, nd=code.n * code.d, nk=code.n * 3, r=_list(r), v=_list(v),
                                phi=_list(phi), w=_list(w), r0=repr(float(r[0, 0])), repeats=REPEATS, calls=CALLS))
    exe = os.path.join(folder, "harness")
    cc = shutil.which("cc") or shutil.which("gcc")
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-o", exe, os.path.join(folder, "harness.c"),
                    os.path.join(folder, f"{p}.c"), "-lm"], check=True, capture_output=True, text=True)
    lines = subprocess.run([exe], check=True, capture_output=True, text=True).stdout.splitlines()
    ns = [float(ln.split()[1]) for ln in lines if ln.startswith("ns ")]
    u = np.array([float(ln.split()[1]) for ln in lines if ln.startswith("u ")]).reshape(code.n, 3)
    want = np.asarray(cl.commands(1.3, cl.layout.pack(r, v, phi, w)))
    return min(ns) * 1e-9, float(np.max(np.abs(u - want))), (r, v, phi, w)


def bench_c_latency(out):
    """The row: C per call against the JAX and numpy controllers, both paper teams."""
    row = {"calls": CALLS, "repeats": REPEATS, "compiler": subprocess.run(
        [shutil.which("cc") or "cc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]}
    for name in ("paper-leader", "paper-position"):
        sc = fx.load_scenario(name)
        laws = {"jax": fx.make_torque_law(sc, engine="jax"), "numpy": fx.make_torque_law(sc, engine="numpy")}
        cl = sc.problem.closed_loop
        from formatrix.control.export_c import c_law

        through_ctypes = c_law(cl)             # the C law called from Python (fx.controller(..., engine="c"))
        best = {"c": np.inf, "jax": np.inf, "numpy": np.inf, "ctypes": np.inf}
        with tempfile.TemporaryDirectory() as tmp:
            for _ in range(3):                    # alternated: the machine's load changes
                c_s, diff, (r, v, phi, w) = c_timing(sc, tmp)
                best["c"] = min(best["c"], c_s)
                q, qd = np.column_stack([r, phi]), np.column_stack([v, w])
                for eng, calls in (("jax", 2000), ("numpy", 300)):
                    law = laws[eng]
                    t0 = time.perf_counter()
                    for _ in range(calls):
                        law(1.3, q, qd)
                    best[eng] = min(best[eng], (time.perf_counter() - t0) / calls)
                y = cl.layout.pack(r, v, phi, w)
                t0 = time.perf_counter()
                for _ in range(5000):
                    through_ctypes(1.3, y)
                best["ctypes"] = min(best["ctypes"], (time.perf_counter() - t0) / 5000)
        row[name] = {"c_us": 1e6 * best["c"], "jax_us": 1e6 * best["jax"], "numpy_us": 1e6 * best["numpy"],
                     "c_through_ctypes_us": 1e6 * best["ctypes"],
                     "c_vs_python_max_abs_diff_Nm": diff, "jax_over_c": best["jax"] / best["c"]}
    out["c_latency"] = row
    return row


def table_row(row) -> str:
    q = row["paper-leader"]
    return (f"| torques in C, paper team (leader) | JAX controller {q['jax_us']:.1f} us, numpy {q['numpy_us']:.0f} us "
            f"per call | C (export-c, -O2) {q['c_us']:.2f} us per call (diff {q['c_vs_python_max_abs_diff_Nm']:.1e} N m; "
            f"{q['c_through_ctypes_us']:.1f} us from Python through ctypes) | "
            f"{q['jax_over_c']:.0f}x vs JAX | <= 2 us | {'yes' if q['c_us'] <= 2 else 'no'} |")
