"""The project's FMUs built once per test session (fixture ``project_builds``, tests/conftest.py).

Each FMU of ``cosim.build.FMU_SPECS`` is built on first use, as ``python -m cosim.build`` builds it:
the plant and the controller together with the closed loop's packages (``build_fmus``: the two
FMUs, ``ClosedLoop.ssp``, ``ClosedLoop.fmu``), every other FMU alone (``build_fmu``). A test that
needs a project root (a directory whose ``dist/`` the shipped scenarios point at) gets one of its
own with copies of the files it names (:meth:`ProjectBuilds.dist`), so no test sees another's
files, and none is built twice.

Under pytest-xdist the workers share one build directory (the run's temporary root), each FMU
built by the first worker that needs it while the others wait on its lock.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from filelock import FileLock

LOOP = ("plant", "controller")


class ProjectBuilds:
    """The FMUs of one session, built into ``directory`` on first use.

    Parameters
    ----------
    directory : Path
        Where the builds go: ``loop/`` (plant, controller and the packages), ``<name>/`` for any
        other FMU. Shared by the processes of one run (a lock per build).
    """

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def _built(self, key: str, build) -> Path:
        out = self.directory / key
        done = self.directory / f"{key}.done"
        with FileLock(str(self.directory / f"{key}.lock")):
            if not done.exists():
                if out.exists():                   # a build that failed part-way: start afresh
                    shutil.rmtree(out)
                build(out)
                done.write_text("built\n")
        return out

    def loop(self) -> dict[str, Path]:
        """``{"plant", "controller", "ssp", "container"}`` -> path, as ``build_fmus`` writes them."""
        from cosim.build import FMU_SPECS, build_fmus
        from cosim.packaging import CONTAINER_NAME, SSP_NAME

        def build(out):
            built = build_fmus(out, LOOP)
            assert set(built) == set(LOOP), f"the loop built {sorted(built)} only"

        out = self._built("loop", build)
        paths = {name: out / f"{FMU_SPECS[name].model}.fmu" for name in LOOP}
        return {**paths, "ssp": out / SSP_NAME, "container": out / CONTAINER_NAME}

    def fmu(self, name: str) -> Path:
        """The path of FMU ``name`` (a key of ``cosim.build.FMU_SPECS``)."""
        from cosim.build import FMU_SPECS, build_fmu

        if name in LOOP:
            return self.loop()[name]
        out = self._built(name, lambda out: build_fmu(name, out))
        return out / f"{FMU_SPECS[name].model}.fmu"

    def dist(self, dest: str | os.PathLike, names, packages: bool = False) -> dict[str, Path]:
        """Copies of the FMUs ``names`` (and, with ``packages``, of ``ClosedLoop.ssp`` and
        ``ClosedLoop.fmu``) in the directory ``dest``; ``{name: copy}`` (``"ssp"``,
        ``"container"`` for the packages)."""
        dest = Path(dest)
        dest.mkdir(parents=True, exist_ok=True)
        sources = {name: self.fmu(name) for name in names}
        if packages:
            loop = self.loop()
            sources.update(ssp=loop["ssp"], container=loop["container"])
        return {name: Path(shutil.copy2(path, dest / path.name)) for name, path in sources.items()}
