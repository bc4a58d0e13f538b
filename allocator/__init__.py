"""allocator: geometric error models and least-cost precision allocation for machine tools.

The main entry points::

    machine = allocator.load_model("shoe_last")        # or a path to your own TOML file
    model = allocator.error_model(machine, station=1)
    model.error({"z": 350, "x": -150, "c": 198}, {"o-a1.pos.ay": 1e-5})
    model.jacobian({"z": 350, "x": -150, "c": 198})
    allocator.probability(machine, "way2", station=1, pose={"z": 350, "x": -150, "c": 300})
    allocator.allocate(machine, target=0.667, radius=0.05)

The folders follow the data flow:

* :mod:`allocator.model` — model files, the machine record, standards tables, grades → σ;
* :mod:`allocator.kinematics` — transforms and the symbolic error model of a station;
* :mod:`allocator.analysis` — workspace analysis and Eq. (6) sensitivity;
* :mod:`allocator.synthesis` — exact first-order probability and Monte Carlo;
* :mod:`allocator.allocation` — the abstract allocation problem, its solvers, and the
  machine-level glue (:mod:`allocator.allocation.design`);
* :mod:`allocator.report` — figures, atomic output files and the report sections;

beside them :mod:`allocator.prob` (exact probabilities on arrays), :mod:`allocator.compiled`
(generated C) and :mod:`allocator.cli`.
"""

# First: when this process is the allocator command, Ctrl-C while the libraries load ends in
# one line (importing the module installs the handler; allocator.cli.main takes over later).
from .cli import interrupts as _cli_interrupts  # noqa: E402, F401

import importlib
import importlib.abc
import importlib.util
import sys
import types

# Modules that once lived at the package root keep their public names
# (``allocator.montecarlo``, ``from allocator import workspace``, …). They are imported on
# first use, so that ``import allocator`` stays as light as before.
_MOVED = {
    "design": "allocator.allocation.design",
    "errormodel": "allocator.kinematics.errormodel",
    "evaluate": "allocator.kinematics.evaluate",
    "transforms": "allocator.kinematics.transforms",
    "figures": "allocator.report.figures",
    "figures_allocation": "allocator.report.figures_allocation",
    "io": "allocator.report.io",
    "montecarlo": "allocator.synthesis.montecarlo",
    "sensitivity": "allocator.analysis.sensitivity",
    "workspace": "allocator.analysis.workspace",
    "standards": "allocator.model.standards",
    "tolerances": "allocator.model.tolerances",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``import allocator.<old name>`` to the module at its new place."""

    def find_spec(self, fullname, path=None, target=None):
        prefix, _, name = fullname.rpartition(".")
        if prefix == __name__ and name in _MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        return importlib.import_module(_MOVED[spec.name.rpartition(".")[2]])

    def exec_module(self, module):
        pass  # already executed at its new place


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())


def __getattr__(name: str):
    if name in _STAGE_FUNCTIONS:
        value = getattr(importlib.import_module(_STAGE_FUNCTIONS[name]), name)
        globals()[name] = value
        return value
    if name in _MOVED:
        module = importlib.import_module(_MOVED[name])
        globals()[name] = module
        return module
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class _LazyModule(types.ModuleType):
    """A stand-in for a heavy module that imports it on first attribute access."""

    def __getattr__(self, attr: str):
        module = importlib.import_module(self.__name__)
        # Later look-ups skip this method: the attribute is cached on the stand-in.
        value = getattr(module, attr)
        setattr(self, attr, value)
        return value


def _lazy_module(name: str) -> types.ModuleType:
    """``cp = _lazy_module("cvxpy")`` in place of ``import cvxpy as cp``.

    cvxpy, scipy.stats, scipy.optimize and matplotlib together cost about a second to import;
    most commands (``allocator check``, a single probability) never touch them, so the import
    waits until a function first uses the module.
    """
    return sys.modules.get(name) or _LazyModule(name)


def _lazy_function(module: str, name: str):
    """``minimize = _lazy_function("scipy.optimize", "minimize")`` for a name imported from a heavy module."""

    def call(*args, **kwargs):
        return getattr(importlib.import_module(module), name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"Calls :func:`{module}.{name}`, imported on first use."
    return call


from .errors import AllocatorError, InfeasibleError, ModelError, SolverError, StandardsError  # noqa: E402
from .kinematics.errormodel import ErrorModel, error_model  # noqa: E402
from .model import Machine, load_model, machine_from_dict  # noqa: E402
from .model.tolerances import budget_vector, sigmas, tolerance_bands  # noqa: E402

# The later stages load on first use (``allocator.allocate`` or ``from allocator import
# allocate``), so that ``import allocator`` and ``allocator check`` stay quick.
_STAGE_FUNCTIONS = {
    "allocate": "allocator.allocation.design",
    "certify": "allocator.synthesis.certificate",
    "critical_pose": "allocator.synthesis.exact",
    "probability": "allocator.synthesis.exact",
}

__all__ = [
    "AllocatorError", "ErrorModel", "InfeasibleError", "Machine", "ModelError", "SolverError", "StandardsError",
    "allocate", "budget_vector", "certify", "critical_pose", "error_model", "load_model", "machine_from_dict", "probability",
    "sigmas", "tolerance_bands",
]
__version__ = "0.1.0"
