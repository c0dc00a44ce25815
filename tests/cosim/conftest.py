"""Shared fixtures of the co-simulation tests: stand-in FMUs built once per session. The stand-in
loop's scenario text is ``nfbc_testing.loops.loop_text``."""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

STANDINS = Path(__file__).parent / "standins"
PYTHON_STANDINS = {
    "integrator": "nfbc_standin_integrator.py",
    "gain": "nfbc_standin_gain.py",
    "source": "nfbc_standin_source.py",
    "faulty": "nfbc_standin_faulty.py",
}


@pytest.fixture(scope="session")
def standins(tmp_path_factory) -> dict[str, Path]:
    """name -> path of each stand-in FMU (plus 'notzip' and 'nomd', two broken .fmu files)."""
    from pythonfmu.builder import FmuBuilder

    out = tmp_path_factory.mktemp("standin_fmus")
    fmus = {name: FmuBuilder.build_FMU(STANDINS / script, dest=out)
            for name, script in PYTHON_STANDINS.items()}
    notzip = out / "NotAZip.fmu"
    notzip.write_text("this is not a zip archive\n")
    nomd = out / "NoModelDescription.fmu"
    import zipfile

    with zipfile.ZipFile(nomd, "w") as zf:
        zf.writestr("README.txt", "a zip without modelDescription.xml")
    fmus["notzip"] = notzip
    fmus["nomd"] = nomd
    return fmus


@pytest.fixture
def write_scenario(tmp_path):
    """Write a scenario TOML (text with {integrator}-style placeholders for stand-in paths)."""

    def _write(text: str, standins: dict[str, Path], name: str = "scn.toml") -> Path:
        body = textwrap.dedent(text)
        for key, path in standins.items():
            body = body.replace("{" + key + "}", str(path))
        p = tmp_path / name
        p.write_text(body)
        return p

    return _write
