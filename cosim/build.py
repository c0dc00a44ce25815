"""Build the project's FMUs with pythonfmu's builder (``FmuBuilder.build_FMU``), with the project's
own linux64 FMI binary (:mod:`cosim.fmi_binary`, ``fmu_src/fmi2_python.c``) in place of pythonfmu's.

Each FMU is staged in a temporary directory and contains, under ``resources/``:

* an entry module with a name unique to the FMU (``nfbc_plant_fmu``, ``nfbc_controller_fmu``):
  pythonfmu imports the slave by that name, and two FMUs whose modules share a name collide in one
  process (the second gets the first one's cached module);
* the project packages the slave needs, copied from this repository (``plant_model/``, and from
  ``fmu_src/`` only the FMI layer, ``native.py`` and the RK4 step (``PLANT_FMU_SUPPORT``) for the
  plants; the whole of ``fmu_src/``
  for the controller).
  Both FMUs carry a package named ``fmu_src``; the entry module imports its own FMU's copies and
  keeps them under private names, whatever same-named modules the process holds (another FMU's, or
  the host's installed project; see the entry module's docstring). So each FMU runs the code it was
  built with, and neither disturbs the host nor the other FMU;
* compiled helpers, built here with the system C compiler (:mod:`fmu_src.native`): the
  controller's ``fmu_src/core/_kernel.so`` and the plants' ``plant_model/_plant.so``. Without a
  compiler the build prints a note and the FMU runs its Python (numpy) code, compiling the helper
  on first use into the user's cache if a compiler is there at run time;
* ``requirements.txt`` with the third-party packages it imports (bounds from pyproject.toml), for
  ``pythonfmu deploy``;
* the bytecode of every module but the entry module (:func:`_add_bytecode`: checked-hash pycs in
  ``__pycache__/``, compiled from the very bytes packaged), so that a load does not compile the
  sources; the entry module's loader falls back to a module's source when its pyc is missing, of
  another Python, stale or unreadable;
* in an FMU bundling the controller's core, ``fmu_src/core/_linalg_table.npz``: the scipy results
  its shipped configurations need when a controller is built (:func:`_write_linalg_table`,
  ``fmu_src/core/discretize.py``), so that a load imports no scipy for them.

When both FMUs are built, the closed loop is also packaged for other tools
(:mod:`cosim.packaging`): ``ClosedLoop.ssp`` (SSP 1.0, runs in libcosim) and ``ClosedLoop.fmu``
(one container FMU, fmu-manipulation-toolbox), next to the FMUs.

Usage::

    python -m cosim.build [--out dist] [plant] [controller] [dc_motor] [pid] [exact]

A controller FMU for one configuration file: :func:`build_config_controller` (``nfbc build
--config FILE.toml``).
"""
from __future__ import annotations

import argparse
import functools
import os
import shutil
import sys
import tempfile
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
# what the plant FMUs bundle of fmu_src/: the FMI layer, the C loader and the shared RK4 step
PLANT_FMU_SUPPORT = ("fmu_src/fmi", "fmu_src/native.py", "fmu_src/core/__init__.py",
                     "fmu_src/core/rk4.py", "fmu_src/core/rk4.h")
# the table of scipy results of an FMU bundling the controller's core (fmu_src/core/discretize.py)
LINALG_TABLE = "fmu_src/core/_linalg_table.npz"

__all__ = ["FMU_SPECS", "FmuSpec", "build_fmus", "build_fmu", "build_config_controller",
           "config_controller_spec"]


@dataclass(frozen=True)
class FmuSpec:
    """What goes into one FMU.

    model : slave class name (also the FMU's modelIdentifier and file name)
    module : entry module name, unique among the project's FMUs
    target : module that defines ``model``, imported from the bundled copy
    sources : repository paths (directories or files) to bundle, relative to the repository
    requirements : third-party distributions the bundled code imports
    base : class in ``target`` that ``model`` derives from under a new name (None: ``target``
        defines ``model`` itself); for controllers built for one configuration
    files : extra ``(absolute source, path inside resources/)`` files, e.g. a built-in configuration
    """

    model: str
    module: str
    target: str
    sources: tuple[str, ...]
    requirements: tuple[str, ...]
    base: str | None = None
    files: tuple[tuple[str, str], ...] = ()

    @property
    def packages(self) -> tuple[str, ...]:
        return tuple(sorted({Path(s).parts[0] for s in self.sources}))

    @property
    def private_prefix(self) -> str:
        """Prefix of the names under which the FMU keeps its bundled modules in sys.modules."""
        return f"_{self.module}__"


FMU_SPECS: dict[str, FmuSpec] = {
    "plant": FmuSpec(
        model="FlexibleJointPlant",
        module="nfbc_plant_fmu",
        target="plant_model.plant_fmu",
        sources=("plant_model", *PLANT_FMU_SUPPORT),
        requirements=("numpy",),
    ),
    # The controller FMU: fmu_src/controller_fmu.py defines NeuroFuzzyController on top of
    # fmu_src.core.stack. Built only once that module exists (see build_fmus).
    "controller": FmuSpec(
        model="NeuroFuzzyController",
        module="nfbc_controller_fmu",
        target="fmu_src.controller_fmu",
        sources=("fmu_src",),
        requirements=("numpy", "scipy", "msgspec"),
    ),
    # The m = 3 plant: a single-link arm on a DC motor (plant_model/dc_motor_fmu.py).
    "dc_motor": FmuSpec(
        model="DcMotorArm",
        module="nfbc_dc_motor_fmu",
        target="plant_model.dc_motor_fmu",
        sources=("plant_model", *PLANT_FMU_SUPPORT),
        requirements=("numpy",),
    ),
    # Baselines with the controller's y -> u interface (docs/baselines.md).
    "pid": FmuSpec(
        model="PidController",
        module="nfbc_pid_fmu",
        target="fmu_src.pid_fmu",
        sources=("fmu_src",),
        requirements=("numpy", "scipy", "msgspec"),
    ),
    "exact": FmuSpec(
        model="ExactModelController",
        module="nfbc_exact_fmu",
        target="plant_model.exact_fmu",
        sources=("fmu_src", "plant_model"),
        requirements=("numpy", "scipy", "msgspec"),
    ),
}

_ENTRY_TEMPLATE = '''\
"""Entry module of the {model} FMU (written by cosim/build.py; the model is {target}).

The FMU's binary imports this module by its FMU-unique name (resources/slavemodule.txt) and takes
the class named like the model. It imports the copies of the project packages
{packages} bundled next to it, whatever modules of those names the process already holds (another
FMU's copies, or the host's installed project):

1. modules of those names are set aside, this FMU's copies imported under their own names (so that
   their absolute imports at module level find each other), then the set-aside modules are put back;
2. this FMU's modules stay registered under private names, ``{prefix}<name>``, with ``__package__``
   to match, so that a relative import done later inside a function still finds this FMU's copy.
   (An absolute import of a project package inside a function would find the host's: don't.)
3. the binary inserts this directory at the front of sys.path to import this module (pythonfmu's:
   on every fmi2Instantiate); it is taken out again, so that later imports in the host are not
   served from this FMU.

pythonfmu 0.7.0's binary (the win64 one) executes this file again in every fmi2Instantiate (to find
the slave class among its top-level names) and then releases one reference to this module's
namespace that it never took; each execution therefore takes one reference first. (The project's
linux64 binary imports it once: one reference, once.) The packages are imported only once.
"""
import ctypes as _ctypes
import importlib
import os
import sys
from importlib.machinery import (EXTENSION_SUFFIXES, SOURCE_SUFFIXES, ExtensionFileLoader,
                                 FileFinder, SourceFileLoader)

_ctypes.pythonapi.Py_IncRef.argtypes = [_ctypes.py_object]
_ctypes.pythonapi.Py_IncRef(globals())

_PACKAGES = {packages!r}
_PREFIX = {prefix!r}
_HERE = os.path.dirname(os.path.abspath(__file__))


class _Loader(SourceFileLoader):
    """This FMU's modules: from the bytecode shipped beside each source (``__pycache__/``,
    compiled at build from these very sources, checked against their hash when imported), from
    the source when that bytecode is missing, of another Python, stale or unreadable."""

    def get_code(self, fullname):
        try:
            return super().get_code(fullname)
        except Exception:  # noqa: BLE001 - corrupt bytecode (bad marshal data...): the source
            return self.source_to_code(self.get_data(self.path), self.path)


def _finder(path):
    """The import system's path hook for this FMU's directories (others: not ours)."""
    if path != _HERE and not path.startswith(_HERE + os.sep):
        raise ImportError("not in this FMU's resources")
    return FileFinder(path, (ExtensionFileLoader, EXTENSION_SUFFIXES), (_Loader, SOURCE_SUFFIXES))


def _import_own(target):
    def ours(name):
        return name.partition(".")[0] in _PACKAGES

    saved = {{name: module for name, module in sys.modules.items() if ours(name)}}
    for name in saved:
        del sys.modules[name]
    sys.path.insert(0, _HERE)
    # this FMU's directories are served by _Loader (the finders stay cached for them, so that an
    # import done later inside a function is served alike); the hook is only in place meanwhile
    sys.path_hooks.insert(0, _finder)
    sys.path_importer_cache[_HERE] = _finder(_HERE)
    try:
        module = importlib.import_module(target)
    finally:
        sys.path_hooks.remove(_finder)
        sys.path.remove(_HERE)
        own = {{name: sys.modules.pop(name) for name in [n for n in sys.modules if ours(n)]}}
        sys.modules.update(saved)
    for name, mod in own.items():
        private = _PREFIX + name
        mod.__package__ = private if hasattr(mod, "__path__") else private.rpartition(".")[0]
        if getattr(mod, "__spec__", None) is not None:
            mod.__spec__.name = private
        sys.modules[private] = mod
    return module, own


if "_OWN_MODULES" not in globals():  # first execution: the import proper
    _MODULE, _OWN_MODULES = _import_own({target!r})  # keyed by the packages' own names
    _CLASS = {class_expr}
{model} = _CLASS
if getattr(sys.modules.get(__name__), "__dict__", None) is globals():  # loaded as a module (not
    # executed by pythonfmu's builder, which removes its own sys.path entry afterwards)
    sys.path[:] = [p for p in sys.path if not (p and os.path.realpath(p) == os.path.realpath(_HERE))]
'''


def _one_line(exc: BaseException) -> str:
    """An exception as one line, with a compiler's first message when there is one."""
    stderr = getattr(exc, "stderr", None)
    text = stderr.decode("utf-8", "replace") if isinstance(stderr, bytes) else (stderr or "")
    return " ".join(f"{exc} {text.strip().splitlines()[0] if text.strip() else ''}".split())


def _requirements(spec: FmuSpec) -> str:
    """Requirement lines for ``spec``, with the version bounds of pyproject.toml."""
    with open(REPO / "pyproject.toml", "rb") as f:
        declared = {canonicalize_name(Requirement(d).name): d
                    for d in tomllib.load(f)["project"]["dependencies"]}
    return "".join(declared.get(canonicalize_name(name), name) + "\n"
                   for name in spec.requirements)


def _stage(spec: FmuSpec, staging: Path) -> tuple[Path, list[Path]]:
    # fmi2_python.c is the FMU's binary (compiled into binaries/linux64/), not a resource
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "fmi2_python.c")
    tops: set[Path] = set()
    for source in spec.sources:
        src = REPO / source
        dst = staging / source
        if src.is_dir():
            shutil.copytree(src, dst, ignore=ignore, dirs_exist_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
        tops.add(staging / Path(source).parts[0])
    kernel_src = staging / "fmu_src" / "core" / "_kernel.c"
    if kernel_src.is_file():  # ship the controller's compiled kernel (optional: numpy otherwise)
        from fmu_src.core.kernel import compile_kernel
        try:
            compile_kernel(kernel_src.with_suffix(".so"))
        except Exception as exc:  # noqa: BLE001 - no compiler: the FMU runs its numpy path
            print(f"build: compiled kernel skipped ({exc}); the FMU uses its numpy path")
    plant_src = staging / "plant_model" / "_plant.c"
    if plant_src.is_file():  # ship the plants' compiled RK4 steps (optional: Python otherwise)
        from fmu_src.native import CFLAGS, compile_to
        try:
            compile_to(plant_src, plant_src.with_suffix(".so"), CFLAGS)
        except Exception as exc:  # noqa: BLE001 - no compiler: the FMU runs its Python steps
            print(f"build: compiled plant steps skipped ({_one_line(exc)}); {spec.model} uses "
                  "its Python steps")
    for top in tops:  # a package copied in part gets a plain __init__ of its own
        init = top / "__init__.py"
        if not init.exists():
            init.write_text(f'"""Part of the {top.name} package bundled in an FMU."""\n')
    entry = staging / f"{spec.module}.py"
    for src, dst in spec.files:
        (staging / dst).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, staging / dst)
    if (staging / "fmu_src" / "core" / "discretize.py").is_file():   # the controller's core
        _write_linalg_table(spec, staging / LINALG_TABLE)
    class_expr = (f"_MODULE.{spec.model}" if spec.base is None else
                  f"type({spec.model!r}, (_MODULE.{spec.base},), {{'__module__': __name__}})")
    entry.write_text(_ENTRY_TEMPLATE.format(model=spec.model, target=spec.target,
                                            packages=spec.packages, prefix=spec.private_prefix,
                                            class_expr=class_expr))
    requirements = staging / "requirements.txt"
    requirements.write_text(_requirements(spec))
    return entry, sorted(tops) + [requirements]


def _shipped_configs(spec: FmuSpec) -> list:
    """The configurations an FMU bundling the controller's core runs without a parameter set: its
    built-in file (``nfbc build --config``), else every base configuration and bundled file."""
    from fmu_src.controller_fmu import BASE_CONFIGS, CONFIG_DIR, base_config

    builtin = [src for src, dst in spec.files if dst.startswith("fmu_src/configs/builtin/")]
    if builtin:
        from fmu_src.core.config_file import load_config

        return [load_config(path) for path in builtin]
    names = [*BASE_CONFIGS, *sorted(p.name for p in CONFIG_DIR.glob("*.toml"))]
    return [base_config(name).with_parameters({}) for name in names]   # as the FMU builds it


def _write_linalg_table(spec: FmuSpec, path: Path) -> None:
    """The scipy results (fmu_src/core/discretize.py) that the controllers of the FMU's shipped
    configurations compute when built: the filters' discretisations and the smoothing levels'
    noise gains, keyed by their exact inputs, so that loading the FMU imports no scipy for them.

    They are computed here with scipy, as the FMU would compute them; an input that the FMU meets
    and this table lacks (a parameter set by the host...) is computed by scipy in the FMU."""
    from fmu_src.core import discretize, noise
    from fmu_src.core.stack import Controller

    noise.noise_gain.cache_clear()     # so that every gain is computed (and recorded) here
    with discretize.recording() as entries:
        for cfg in _shipped_configs(spec):
            ctrl = Controller(cfg)
            # what the controller discretises on first use (stack.Controller's lazy parts)
            ctrl.levels
            ctrl.reference.Phi
            for svf in (getattr(ctrl, "svf_y", None), getattr(ctrl, "svf_u", None)):
                if svf is not None:
                    svf.Phi
            if ctrl.backstepping.gains.derivative == "command_filter":
                ctrl.backstepping._command_filter
    discretize.write_table(entries, path)


def _install_binary(fmu: Path, model: str, staging: Path) -> None:
    """Replace pythonfmu's linux64 binary by the project's (cosim/fmi_binary.py), recording this
    interpreter in resources/python.cfg. Without a compiler or Python.h the FMU keeps pythonfmu's
    binary (Python hosts only), with a note; ``NFBC_FMI_BINARY=pythonfmu`` keeps it on purpose."""
    from .fmi_binary import BinaryError, compile_binary, install

    if os.environ.get("NFBC_FMI_BINARY", "") == "pythonfmu":
        return
    try:
        interp = _build_interpreter()
        install(fmu, model, compile_binary(staging / "_fmi2_binary.so", interp), interp)
    except BinaryError as exc:
        print(f"build: {model} keeps pythonfmu's linux64 binary ({exc}); it then runs in Python "
              "hosts only (docs/fmu-hosting.md)")


def _add_bytecode(fmu: Path, spec: FmuSpec) -> None:
    """Add to ``fmu`` the bytecode of every Python module of its resources (but the entry module),
    compiled by this interpreter from the very bytes packaged, as checked-hash pycs in
    ``__pycache__/`` beside each: the FMU's interpreter (this one: resources/python.cfg) then
    imports them instead of compiling the sources at every load, after checking each against its
    source's hash; another Python (another cache tag), a source edited after extraction or an
    unreadable pyc falls back to the source (the entry module's loader)."""
    import importlib.util
    import py_compile

    from .fmi_binary import _rewrite_zip

    entry = f"resources/{spec.module}.py"
    added = {}
    with zipfile.ZipFile(fmu) as z, tempfile.TemporaryDirectory(prefix="nfbc_pyc_") as tmp:
        for name in z.namelist():
            if not (name.startswith("resources/") and name.endswith(".py")) or name == entry:
                continue
            rel = name[len("resources/"):]
            src = Path(tmp) / rel
            src.parent.mkdir(parents=True, exist_ok=True)
            src.write_bytes(z.read(name))
            pyc = Path(importlib.util.cache_from_source(str(src)))
            py_compile.compile(str(src), cfile=str(pyc), dfile=rel, doraise=True,
                               invalidation_mode=py_compile.PycInvalidationMode.CHECKED_HASH)
            added["resources/" + pyc.relative_to(tmp).as_posix()] = pyc.read_bytes()
    _rewrite_zip(fmu, added)


@functools.lru_cache(maxsize=1)
def _build_interpreter():
    from .fmi_binary import probe

    return probe(sys.executable, ())


def available(name: str) -> bool:
    """Whether the repository holds the sources of FMU ``name``."""
    spec = FMU_SPECS[name]
    return (REPO / (spec.target.replace(".", "/") + ".py")).is_file()


def build_fmu(name: str, out_dir: str | Path = "dist", spec: FmuSpec | None = None) -> Path:
    """Build one FMU (a key of FMU_SPECS, or ``spec``) into ``out_dir``; return its path."""
    from pythonfmu.builder import FmuBuilder

    if spec is None and not available(name):
        raise FileNotFoundError(f"FMU {name!r}: {FMU_SPECS[name].target} does not exist in {REPO}")
    spec = spec or FMU_SPECS[name]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"nfbc_{name}_") as tmp:
        staging = Path(tmp)
        entry, project_files = _stage(spec, staging)
        path_before = list(sys.path)
        try:
            fmu = FmuBuilder.build_FMU(entry, dest=out_dir / f"{spec.model}.fmu",
                                       project_files=project_files,
                                       canGetAndSetFMUstate=True, canSerializeFMUstate=True)
            _install_binary(Path(fmu), spec.model, staging)
            _add_bytecode(Path(fmu), spec)
        finally:
            # The builder imports the entry module from the staging directory and leaves it in
            # sys.modules and sys.path; a later load of the built FMU in this process must import
            # the FMU's own copy instead.
            sys.modules.pop(spec.module, None)
            for name in [n for n in sys.modules if n.startswith(spec.private_prefix)]:
                del sys.modules[name]
            sys.path[:] = path_before
    return Path(fmu)


def config_controller_spec(config: str | Path, name: str | None = None) -> FmuSpec:
    """The spec of a controller FMU built for one configuration file (``nfbc build --config``).

    The file is bundled as ``fmu_src/configs/builtin/<file name>``; the FMU's ``config`` parameter
    defaults to it and its variables are sized by that configuration (fmu_src/controller_fmu.py).
    ``name`` (default: the configuration's ``name``, CamelCase, + "Controller") is the model
    identifier. The entry module's name carries a hash of the file, so that two such FMUs with
    different configurations can be loaded in one process.
    """
    import hashlib
    import re

    from fmu_src.core.config_file import load_config

    path = Path(config).expanduser().resolve()
    cfg = load_config(path)                      # refuses an inconsistent file, with the reason
    if name is None:
        words = re.findall(r"[A-Za-z0-9]+", cfg.name if cfg.name != "default" else path.stem)
        name = "".join(w[:1].upper() + w[1:] for w in words) + "Controller"
    if not (name.isidentifier() and name.isascii()) or name.startswith("_"):
        raise ValueError(f"--name {name!r}: must be an ASCII identifier not starting with '_'")
    taken = {s.model for s in FMU_SPECS.values()}
    if name in taken:
        raise ValueError(f"--name {name!r}: taken by a project FMU ({', '.join(sorted(taken))})")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:10]
    base = FMU_SPECS["controller"]
    return FmuSpec(model=name, module=f"nfbc_{name.lower()}_{digest}_fmu", target=base.target,
                   sources=base.sources, requirements=base.requirements,
                   base=base.model, files=((str(path), f"fmu_src/configs/builtin/{path.name}"),))


def build_config_controller(config: str | Path, out_dir: str | Path = "dist",
                            name: str | None = None) -> Path:
    """Build a controller FMU for the configuration file ``config`` (see config_controller_spec)."""
    spec = config_controller_spec(config, name)
    return build_fmu(spec.model, out_dir, spec=spec)


def build_fmus(out_dir: str | Path = "dist", which=("plant", "controller"),
               package: bool = True) -> dict[str, Path]:
    """Build the FMUs named in ``which`` into ``out_dir``.

    Returns ``{name: path}``. The controller is skipped (absent from the result) while
    ``fmu_src/controller_fmu.py`` does not exist; any other name is an error. With ``package``
    and both FMUs built, ``out_dir`` also receives ``ClosedLoop.ssp`` and ``ClosedLoop.fmu``
    (:func:`cosim.packaging.build_ssp`, :func:`cosim.packaging.build_container`; not in the
    result, which holds the built FMUs only).
    """
    unknown = [n for n in which if n not in FMU_SPECS]
    if unknown:
        raise ValueError(f"unknown FMU(s) {unknown}; known: {sorted(FMU_SPECS)}")
    built = {name: build_fmu(name, out_dir) for name in which if available(name)}
    if package and {"plant", "controller"} <= built.keys():
        from .packaging import build_container, build_ssp

        build_ssp(out_dir, built)
        build_container(out_dir, built)
    return built


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cosim.build", description=__doc__.split("\n")[0])
    parser.add_argument("which", nargs="*", choices=[[], *sorted(FMU_SPECS)],
                        help="FMUs to build (default: all whose sources exist)")
    parser.add_argument("--out", default="dist", help="output directory (default: dist)")
    args = parser.parse_args(argv)
    args.which = args.which or list(FMU_SPECS)
    try:
        built = build_fmus(args.out, tuple(args.which))
    except Exception as exc:
        print(f"build failed: {exc}", file=sys.stderr)
        return 1
    for name in args.which:
        print(f"{name}: {built[name]}" if name in built else f"{name}: skipped (no sources yet)")
    if {"plant", "controller"} <= built.keys():
        from .packaging import CONTAINER_NAME, SSP_NAME

        print(f"ssp: {Path(args.out) / SSP_NAME}\ncontainer: {Path(args.out) / CONTAINER_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
