"""The public API documents itself and refuses what it does not understand (in the manner of
python-control's ``docstrings_test.py`` and ``kwargs_test.py``).

* Every callable that ``formatrix`` exports (``fx.__all__``) has a docstring, and every
  parameter of it (a class: of its constructor) is documented there in the numpydoc form the
  package uses: a line ``name : description`` (or ``a, b : ...`` for parameters sharing one)
  in a ``Parameters`` section. Every public method and property of an exported class has a
  docstring, and every method documents its parameters the same way.
* Laws, controllers, couplings, robot models, references and the closed loop take their
  parameters by keyword only.
* No function anywhere in the package silently swallows unknown keywords: each one with
  ``**kwargs`` is listed below with a call that passes an unknown option, and that call must
  raise an error naming the option. A new ``**kwargs`` function fails this test until it is
  listed (and honours or rejects its options).
"""

import importlib
import inspect
import pkgutil
import re

import numpy as np
import pytest

import formatrix as fx

EXPORTED = {name: getattr(fx, name) for name in sorted(fx.__all__)
            if not inspect.ismodule(getattr(fx, name)) and callable(getattr(fx, name))}
#: Classes whose constructors take keyword arguments only.
KEYWORD_ONLY = [fx.BarrierSpring, fx.QuadraticSpring, fx.CompositeCoupling, fx.PointMass, fx.OmniRobot,
                fx.ConstantReference, fx.PaperPath, fx.WaypointSpline, fx.StackedReference, fx.FormationLaw,
                fx.LeaderControl, fx.PositionControl, fx.OrientationControl, fx.ClosedLoop, fx.StateLayout,
                fx.IPSModel, fx.InitialState, fx.Problem, fx.SolverOptions]


def _signature(obj):
    try:
        return inspect.signature(obj)
    except (TypeError, ValueError):       # builtins without a signature
        return None


def _parameters(obj):
    sig = _signature(obj)
    if sig is None:
        return []
    return [p for p in sig.parameters.values() if p.name not in ("self", "cls") and not p.name.startswith("_")]


def documented(docstring: str, name: str, starred: bool = False) -> bool:
    """True when ``docstring`` has a numpydoc entry for parameter ``name``: a line starting with
    ``name :``, possibly in a list ``a, b : ...``; ``*args`` / ``**kwargs`` (``starred``) as a
    line ``**kwargs`` alone or with a type.

    >>> documented("Parameters\\n----------\\nKPa, KIa : float\\n", "KIa")
    True
    >>> documented("x the thing", "x")
    False
    >>> documented("**overrides\\n    Fields of the Problem", "overrides", starred=True)
    True
    """
    item = r"\**\w+"
    if starred:
        return re.search(rf"^[ \t]*\*{{1,2}}{re.escape(name)}(?: :|[ \t]*$)", docstring, re.M) is not None
    return re.search(rf"^[ \t]*(?:{item}, )*{re.escape(name)}(?:, {item})* :", docstring, re.M) is not None


@pytest.mark.parametrize("name", sorted(EXPORTED))
def test_every_export_has_a_docstring_documenting_every_parameter(name):
    obj = EXPORTED[name]
    doc = inspect.getdoc(obj) if not inspect.isclass(obj) else obj.__doc__
    assert doc and doc.strip(), f"fx.{name} has no docstring"
    if inspect.isclass(obj) and issubclass(obj, BaseException):
        return
    missing = [p.name for p in _parameters(obj)
               if not documented(doc, p.name, starred=p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD))]
    assert not missing, (f"fx.{name}: parameters {missing} are not documented (numpydoc: a line "
                         "`name : type [unit]` in a Parameters section)")


def _methods(cls):
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(member, (staticmethod, classmethod)):
            member = member.__func__
        if isinstance(member, property):
            yield name, member
        elif inspect.isfunction(member):
            yield name, member


@pytest.mark.parametrize("name", sorted(n for n, o in EXPORTED.items() if inspect.isclass(o)))
def test_every_public_method_of_an_exported_class_has_a_docstring(name):
    cls = EXPORTED[name]
    missing = [m for m, f in _methods(cls) if not (f.__doc__ or "").strip()
               and not any((getattr(getattr(base, m, None), "__doc__", None) or "").strip()
                           for base in cls.__mro__[1:] if base.__module__.startswith("formatrix"))]
    assert not missing, f"fx.{name}: methods without a docstring: {missing}"


@pytest.mark.parametrize("name", sorted(n for n, o in EXPORTED.items() if inspect.isclass(o)))
def test_every_public_method_documents_its_parameters(name):
    """Methods too (an override may rely on the docstring of the formatrix base it overrides)."""
    cls = EXPORTED[name]
    missing = []
    for m, f in _methods(cls):
        if isinstance(f, property):
            continue
        docs = [inspect.getdoc(f) or ""] + [inspect.getdoc(getattr(base, m)) or "" for base in cls.__mro__[1:]
                                            if base.__module__.startswith("formatrix") and m in vars(base)]
        for p in _parameters(f):
            starred = p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
            if not any(documented(doc, p.name, starred=starred) for doc in docs):
                missing.append(f"{m}({p.name})")
    assert not missing, f"fx.{name}: method parameters not documented (numpydoc): {missing}"


@pytest.mark.parametrize("cls", KEYWORD_ONLY, ids=lambda c: c.__name__)
def test_parameters_are_keyword_only(cls):
    positional = [p.name for p in _parameters(cls)
                  if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.VAR_POSITIONAL)]
    assert not positional, f"{cls.__name__} takes {positional} by position; laws and models take keywords only"


def test_positional_arguments_are_refused_with_the_parameter_names():
    with pytest.raises(TypeError, match="positional"):
        fx.BarrierSpring(1.5, 10.0)
    with pytest.raises(TypeError, match="positional"):
        fx.FormationLaw(fx.Graph(2, [(0, 1)]), fx.QuadraticSpring(z_star=1.0, k=1.0), 0.0)


# ------------------------------------------------------------------------------ **kwargs
def _all_modules():
    yield fx
    for info in pkgutil.walk_packages(fx.__path__, "formatrix."):
        if info.name.endswith("jax_engine") and importlib.util.find_spec("jax") is None:
            continue
        yield importlib.import_module(info.name)


def _var_keyword_functions():
    """``qualified name -> function`` for every function and method of the package that takes ``**kwargs``."""
    out = {}
    for mod in _all_modules():
        for name, obj in vars(mod).items():
            if getattr(obj, "__module__", None) != mod.__name__:
                continue
            members = [(name, obj)] if inspect.isfunction(obj) else (
                [(f"{name}.{m}", f) for m, f in vars(obj).items() if inspect.isfunction(f)] if inspect.isclass(obj) else [])
            for qual, f in members:
                sig = _signature(f)
                if sig and any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
                    out[f"{mod.__name__}.{qual}"] = f
    return out


def _loop():
    g = fx.Graph(2, [(0, 1)])
    return fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0), damping=0.0))


def _initial():
    return fx.InitialState(positions=[[0.0, 0.0], [1.5, 0.0]], velocities=[[0.0, 0.0], [0.0, 0.0]])


def _grab_frame(writer):
    from formatrix import animation

    cls = getattr(animation, writer)
    return lambda: cls.grab_frame(object.__new__(cls), dpi=100)


def _bond_graph_add():
    from formatrix.bondgraph.model import BondGraphBuilder

    return BondGraphBuilder("g").add("C", "spring", stiffnes=1.0)


def _discrete_gradient():
    from formatrix.simulation.discrete_gradient import DiscreteGradient

    return DiscreteGradient(None, 0.0, np.zeros(2), 1.0, closed_loop=_loop(), first_stepp=0.1)


def _problem():
    return fx.Problem(closed_loop=_loop(), initial=_initial(), t_end=1.0)


#: Every ``**kwargs`` function of the package: a call passing it an unknown option, and that option.
UNKNOWN_OPTION_CALLS = {
    "formatrix.simulation.simulate.simulate": (lambda: fx.simulate(_loop(), _initial(), t_end=1.0, rtoll=1e-6), "rtoll"),
    "formatrix.batch.simulate_batch": (lambda: fx.simulate_batch(_problem(), [_initial()], chunks=2), "chunks"),
    "formatrix.simulation.problem.Problem.as_point_masses": (lambda: _problem().as_point_masses(t_endd=2.0), "t_endd"),
    "formatrix.simulation.discrete_gradient.DiscreteGradient.__init__": (_discrete_gradient, "first_stepp"),
    "formatrix.bondgraph.model.BondGraphBuilder.add": (_bond_graph_add, "stiffnes"),
    "formatrix.animation._BlitPillowWriter.grab_frame": (_grab_frame("_BlitPillowWriter"), "dpi"),
    "formatrix.animation._BlitFFMpegWriter.grab_frame": (_grab_frame("_BlitFFMpegWriter"), "dpi"),
}


def test_every_var_keyword_function_is_listed():
    found = set(_var_keyword_functions())
    assert found == set(UNKNOWN_OPTION_CALLS), (
        f"functions taking **kwargs that this test does not exercise: {sorted(found - set(UNKNOWN_OPTION_CALLS))}; "
        f"listed but gone: {sorted(set(UNKNOWN_OPTION_CALLS) - found)}")


@pytest.mark.parametrize("qualname", sorted(UNKNOWN_OPTION_CALLS))
def test_unknown_keywords_are_rejected_by_name(qualname):
    call, option = UNKNOWN_OPTION_CALLS[qualname]
    with pytest.raises((TypeError, ValueError)) as info:
        call()
    assert option in str(info.value), str(info.value)


def test_documented_options_are_honoured():
    """The options simulate() takes directly do reach the solver (none is accepted and dropped)."""
    res = fx.simulate(_loop(), _initial(), t_end=1.0, rtol=1e-5, atol=1e-7, method="RK45", output_dt=0.25)
    assert res.solver_stats["method"] == "RK45"
    assert res.solver_stats["rtol"] == 1e-5 and res.solver_stats["atol"] == 1e-7
    np.testing.assert_allclose(res.t, np.arange(0.0, 1.01, 0.25))
