"""The controller as C99 (formatrix export-c): compiled by the system C compiler, called through
ctypes at random states, equal to the Python law (ClosedLoop.commands, fx.controller) to 1e-12."""

import ctypes
import dataclasses
import shutil
import subprocess

import numpy as np
import pytest

import formatrix as fx
from formatrix.cli import main

CC = shutil.which("cc") or shutil.which("gcc")
# -O0: these tests check values, and the generated code gives the same doubles at any -O level
# (ISO C99 on x86-64: no contraction into FMA, no fast math; every law of this file at -O0 and -O2
# was equal bit for bit at 200 random states each, session 10); -O2 compiles took 2-3x the CPU.
# The -O2 build users get is the one fx.controller(engine="c") makes (test_fx_controller_runs_the_c_law).
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O0", "-shared", "-fPIC"]
RNG_SEED = 14


def compile_c(code, folder):
    """Write the generated C into ``folder`` and build it with the real compiler; the library and its prefix."""
    files = code.write(folder)
    lib = folder / f"lib{code.prefix}.so"
    done = subprocess.run([CC, *FLAGS, "-o", str(lib), files[f"{code.prefix}.c"], "-lm"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return ctypes.CDLL(str(lib))


def _ptr(a):
    return np.ascontiguousarray(a, dtype=np.float64).ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def team(lib, code, t, r, v, phi=None, w=None, zt=None):
    out = np.zeros((code.n, code.commands_per_robot))
    args = [ctypes.c_double(t), _ptr(r), _ptr(v)]
    args += [_ptr(phi), _ptr(w)] if phi is not None else []
    args += [_ptr(zt)] if zt is not None else []
    getattr(lib, f"{code.prefix}_team_commands")(*args, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
    return out


def random_states(cl, rng, count, t_max):
    """States around the initial ones: positions + N(0, 0.3^2) m, velocities, angles, rates at random."""
    n, d = cl.layout.n, cl.layout.d
    v_shape = cl.layout.unpack(np.zeros(cl.layout.size))[1].shape     # (n, d), or (n,) forward speeds
    base = rng.normal(scale=3.0, size=(n, d))
    for _ in range(count):
        r = base + rng.normal(scale=0.3, size=(n, d))
        v = rng.normal(scale=0.5, size=v_shape)
        phi = rng.uniform(-4.0, 4.0, n) if cl.plant.rigid_body else None
        w = rng.normal(scale=1.0, size=n) if cl.plant.rigid_body else None
        yield float(rng.uniform(0.0, t_max)), r, v, phi, w


def robot_measurement(code, i, r, v, phi, w):
    rows = [np.concatenate([r[j], np.atleast_1d(v[j])] + ([[phi[j], w[j]]] if phi is not None else []))
            for j in range(code.n)]
    own = rows[i]
    nb = np.concatenate([rows[j] for j in code.neighbours[i]]) if code.neighbours[i] else np.zeros(1)
    return own, nb


def check_law(cl, lib, code, rng, t_max, per_robot=True):
    K = code.commands_per_robot
    for t, r, v, phi, w in random_states(cl, rng, 20, t_max):
        want = np.asarray(cl.commands(t, cl.layout.pack(r, v, phi, w)))
        got = team(lib, code, t, r, v, phi, w)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        if per_robot:
            for i in range(code.n):
                own, nb = robot_measurement(code, i, r, v, phi, w)
                out = np.zeros(K)
                rc = lib[f"{code.prefix}_robot_commands"](ctypes.c_int(i), ctypes.c_double(t), _ptr(own), _ptr(nb),
                                                          out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
                assert rc == 0
                np.testing.assert_allclose(out, got[i], rtol=1e-15, atol=1e-15)   # the team function's row


@pytest.mark.parametrize("name", ["paper-leader", "paper-position", "paper-leader-diffdrive"])
def test_paper_laws_in_c_equal_the_python_law(name, tmp_path):
    sc = fx.load_scenario(name)
    code = fx.generate_c(sc)
    lib = compile_c(code, tmp_path)
    assert code.commands_kind == "wheel_torques" and code.neighbours is not None
    # t up to 70 s: the paper path's moving phase and its end (a*(t) is evaluated in C from t)
    check_law(sc.problem.closed_loop, lib, code, np.random.default_rng(RNG_SEED), 70.0)
    out = np.zeros(3)
    assert lib[f"{code.prefix}_robot_commands"](6, ctypes.c_double(0.0), _ptr(np.zeros(6)), _ptr(np.zeros(6)),
                                                out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))) == -1


def test_formation_law_alone_on_point_masses(tmp_path):
    pr = fx.load_scenario("paper-leader").problem.as_point_masses(t_end=3.0)
    cl = dataclasses.replace(pr.closed_loop, external=None)
    code = fx.generate_c(cl, prefix="team")
    assert code.prefix == "team" and code.commands_kind == "forces" and code.neighbours[0] == (1, 2)
    check_law(cl, compile_c(code, tmp_path), code, np.random.default_rng(RNG_SEED), 1.0)


@pytest.mark.parametrize("team_kind", ["point_masses", "omni"])
def test_the_dynamic_law_steps_as_fx_controller(team_kind, tmp_path):
    pr = fx.load_scenario("paper-leader").problem
    if team_kind == "point_masses":
        pr = pr.as_point_masses(t_end=3.0)
    cl = pr.closed_loop
    dyn = dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=True))
    code = fx.generate_c(dyn, prefix="dyn")
    assert code.dynamic and code.neighbours is None and "zt" in code.not_local
    lib = compile_c(code, tmp_path)
    ctl = fx.controller(dyn, engine="numpy")
    state = ctypes.create_string_buffer(8 * (2 + 2 * code.m))       # dyn_state: int, double, 2 x zt[m]
    lib.dyn_reset(state)
    rng = np.random.default_rng(RNG_SEED)
    for k, (_, r, v, phi, w) in enumerate(random_states(dyn, rng, 6, 1.0)):
        t = 0.02 * k
        out = np.zeros((code.n, code.commands_per_robot))
        blocks = [_ptr(r), _ptr(v)] + ([_ptr(phi), _ptr(w)] if phi is not None else [])
        lib.dyn_step(state, ctypes.c_double(t), *blocks, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        # the C state machine is fx.controller's: Casimir leaf, then the trapezoid rule
        want = ctl.step(t, positions=r, velocities=v, angles=phi, angular_velocities=w)
        np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12)
    zt = ctl.state["zt"]
    np.testing.assert_allclose(team(lib, code, t, r, v, phi, w, zt=zt), dyn.commands(t, dyn.layout.pack(r, v, phi, w, zt)),
                               rtol=1e-12, atol=1e-12)


def test_a_global_law_gets_no_per_robot_functions():
    code = fx.generate_c(fx.load_scenario("lattice-position"))
    # the sliding term's |lambda| is a norm over the whole team
    assert code.neighbours is None and "not its neighbour" in code.not_local
    assert "_robot_" not in code.header and "No per-robot functions" in code.readme


def test_spline_references_are_written_and_unsupported_ones_named(tmp_path):
    sc = fx.load_scenario("paper-position", overrides={"controller": {"position": {"reference": {
        "type": "waypoints", "times": [0.0, 5.0, 10.0, 12.0], "points": [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [3.0, 1.0]]}}}})
    code = fx.generate_c(sc)
    # the segment look-up (searchsorted: a scan; take: a gather) unrolled; t before, inside and after the knots
    check_law(sc.problem.closed_loop, compile_c(code, tmp_path), code, np.random.default_rng(RNG_SEED), 14.0,
              per_robot=False)
    import error_cases

    with pytest.raises(fx.FormatrixValueError, match="cannot export the reference CumulativeReference to C: it uses "
                                                     "the JAX primitive 'cumsum'"):
        fx.generate_c(error_cases.cumulative_reference_loop())
    with pytest.raises(fx.FormatrixValueError, match="`prefix` must be a C identifier"):
        fx.generate_c(sc, prefix="2-bad")


def test_export_c_cli(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["--quiet", "export-c", "paper-leader", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == \
        ["README.md", "paper_leader.c", "paper_leader.h"]
    readme = (out / "README.md").read_text()
    assert "paper_leader_team_commands(t, positions, velocities, angles, angular_velocities, commands)" in readme
    assert main(["export-c", "no-such-scenario", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("formatrix: error:") and "no-such-scenario" in err
    with pytest.raises(SystemExit) as exc:
        main(["export-c", "--help"])
    assert exc.value.code == 0 and "--prefix" in capsys.readouterr().out


def _primitive_cases():
    import jax
    import jax.numpy as jnp

    def scan(x):
        carry, ys = jax.lax.scan(lambda c, xi: (0.5 * c + xi, c * xi), 0.0, x)
        return jnp.concatenate([ys, carry[None]])

    return {
        "dot": (lambda a, b: a @ b, [(3, 4), (4, 2)], (-2, 2)),
        "batched_dot": (lambda a, b: jnp.einsum("bij,bjk->bik", a, b), [(2, 2, 3), (2, 3, 2)], (-2, 2)),
        "reductions": (lambda x: jnp.stack([jnp.sum(x, axis=0), jnp.max(x, axis=0), jnp.min(x, axis=0)]) + jnp.sum(x),
                       [(3, 4)], (-2, 2)),
        "structure": (lambda x: jnp.concatenate([jnp.flip(x.T, axis=0).reshape(-1), jnp.pad(x[0], (1, 2)),
                                                 jnp.arange(3.0), *jnp.split(x[1], [1])[::-1],
                                                 jnp.broadcast_to(x[:, :1], (2, 2)).reshape(-1)]), [(2, 3)], (-2, 2)),
        "unary": (lambda x: jnp.stack([jnp.sin(x), jnp.cos(x), jnp.tan(x), jnp.arctan(x), jnp.sinh(x), jnp.cosh(x),
                                       jnp.tanh(x), jnp.exp(x), jnp.expm1(x), jnp.abs(x), jnp.sign(x), jnp.floor(x),
                                       jnp.ceil(x), jnp.cbrt(x), jnp.square(x), jax.nn.sigmoid(x), -x, jax.nn.relu(x) - 1.0,
                                       jnp.copy(x) + jnp.arange(5.0) * jax.lax.iota(jnp.float64, 5)]), [(5,)], (-2, 2)),
        "positive": (lambda x: jnp.stack([jnp.log(x), jnp.log1p(x), jnp.sqrt(x), jax.lax.rsqrt(x), x ** -2, x ** 3,
                                          jnp.arcsin(x / (1 + x)), jnp.arccos(x / (1 + x))]), [(5,)], (0.1, 3)),
        "binary": (lambda x, y: jnp.stack([jnp.arctan2(x, y), jnp.maximum(x, y), jnp.minimum(x, y),
                                           jnp.power(jnp.abs(x) + 0.1, y), jnp.fmod(x, jnp.abs(y) + 0.5),
                                           jnp.where(x > y, x, y), jnp.where(((x < y) & (x > 0)) | (x >= 1.5), 1.0, 0.0),
                                           jax.lax.clamp(-0.5, x, 0.5), x / y,
                                           jnp.where((x == y) | (x != 0.5) & (x <= y) & ~(y > 1.0), 1.0, 2.0)]),
                   [(6,), (6,)], (-2, 2)),
        "select3": (lambda x: jax.lax.select_n((x > 0).astype(jnp.int32) + (x > 1).astype(jnp.int32), x, 2 * x, 3 * x),
                    [(6,)], (-2, 2)),
        "lookup": (lambda table, t: jnp.take(table, jnp.clip(jnp.floor(t).astype(jnp.int32), 0, 3), axis=0),
                   [(4, 2), (1,)], (-1, 5)),
        "scan": (scan, [(4,)], (-2, 2)),
    }


def test_every_supported_primitive_in_c_equals_jax(tmp_path):
    """The emitter primitive by primitive (the paper laws use only some): C against jax.jit at seeded random inputs."""
    import jax

    from formatrix.control.export_c import function_c

    cases = _primitive_cases()
    src = tmp_path / "prims.c"
    src.write_text("".join(function_c(fn, shapes, name) for name, (fn, shapes, _) in cases.items()))
    lib = tmp_path / "libprims.so"
    done = subprocess.run([CC, *FLAGS, "-o", str(lib), str(src), "-lm"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    lib = ctypes.CDLL(str(lib))
    rng = np.random.default_rng(RNG_SEED)
    for name, (fn, shapes, (lo, hi)) in cases.items():
        for _ in range(5):
            xs = [rng.uniform(lo, hi, size=sh) for sh in shapes]
            want = np.asarray(jax.jit(fn)(*xs))
            got = np.zeros(want.shape)
            lib[name](*[_ptr(x) for x in xs], got.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=name)


def test_the_models_actuator_limit_is_a_constant(tmp_path):
    from test_deployment import _limited

    pr = _limited(fx.load_scenario("paper-leader").problem, 0.05)
    code = fx.generate_c(pr, prefix="lim")
    assert "const double lim_command_limit[6] = {0.05, 0.05, 0.05, 0.05, 0.05, 0.05};" in code.source
    assert "`lim_command_limit[i]` [N m]" in code.readme
    lib = compile_c(code, tmp_path)
    assert ctypes.c_double.in_dll(lib, "lim_command_limit").value == 0.05


@pytest.mark.parametrize("dynamic", [False, True])
def test_fx_controller_runs_the_c_law(dynamic):
    pr = fx.load_scenario("paper-position").problem
    cl = pr.closed_loop
    if dynamic:
        cl = dataclasses.replace(cl, formation=dataclasses.replace(cl.formation, dynamic=True))
    c, py = fx.controller(cl, engine="c"), fx.controller(cl, engine="numpy")
    assert c.engine == "c"
    for k, (_, r, v, phi, w) in enumerate(random_states(cl, np.random.default_rng(RNG_SEED), 4, 1.0)):
        m = {"positions": r, "velocities": v, "angles": phi, "angular_velocities": w}
        np.testing.assert_allclose(c.step(0.05 * k, m), py.step(0.05 * k, m), rtol=1e-12, atol=1e-12)
