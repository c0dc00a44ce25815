"""FMU files as a scenario names them: the archive checks done before anything unpacks them, and
their model descriptions (:func:`read_model`)."""
from __future__ import annotations

import hashlib
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .schema import ScenarioError

__all__ = ["ModelInfo", "read_model"]


@dataclass(frozen=True)
class ModelInfo:
    """An FMU file with its parsed model description and checksum."""

    path: Path
    md: Any  # fmpy.model_description.ModelDescription
    sha256: str

    @property
    def model_identifier(self) -> str:
        return self.md.coSimulation.modelIdentifier



def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_model(path: Path, label: str = "", need_binary: bool = False) -> ModelInfo:
    """Read an FMU's model description; one-line :class:`ScenarioError` for any broken file.

    Refused: a missing path, a directory, a file that is not a zip or has no modelDescription.xml,
    an entry that could be extracted outside the FMU's folder (absolute, '..', backslash,
    symbolic link), corrupt zip data (every entry's CRC is checked), an unreadable model
    description, FMI other than 2.0, no co-simulation; with ``need_binary`` (co-simulation) also
    no binary for this platform.
    """
    import fmpy

    who = f"{label}: " if label else ""
    path = Path(path)
    if not path.exists():
        hint = " (run `nfbc build`)" if path.parent.name == "dist" else ""
        raise ScenarioError(f"{who}FMU not found: {path}{hint}")
    if not path.is_file():
        raise ScenarioError(f"{who}not a file: {path}")
    if not zipfile.is_zipfile(path):
        raise ScenarioError(f"{who}{path} is not an FMU (not a zip file)")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            if "modelDescription.xml" not in names:
                raise ScenarioError(f"{who}{path} is not an FMU (no modelDescription.xml)")
            _check_members(zf, path, who)
            version = _fmi_version(zf)
        if version != "2.0":  # FMPy cannot always parse other versions' descriptions
            raise ScenarioError(f"{who}{path} is an FMI {version} FMU; only FMI 2.0 is supported")
        md = fmpy.read_model_description(str(path), validate=False)
    except ScenarioError:
        raise
    except Exception as exc:  # broken XML, bad zip members, ...
        msg = " ".join(str(exc).split())
        raise ScenarioError(f"{who}{path} has an unreadable model description: {msg}") from None
    if md.fmiVersion != "2.0":
        raise ScenarioError(f"{who}{path} is an FMI {md.fmiVersion} FMU; only FMI 2.0 is supported")
    if md.coSimulation is None:
        raise ScenarioError(f"{who}{path} does not support co-simulation")
    if need_binary:
        binary = (f"binaries/{fmpy.platform}/{md.coSimulation.modelIdentifier}"
                  f"{fmpy.sharedLibraryExtension}")
        if binary not in names:
            raise ScenarioError(f"{who}{path} has no binary for this platform ({binary})")
    return ModelInfo(path, md, _sha256(path))


def _unsafe_member(info: zipfile.ZipInfo) -> str | None:
    """Why extracting this zip entry could write outside the FMU's folder (None: it cannot)."""
    name = info.filename
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return "an absolute path"
    if "\\" in name:
        return "a backslash (FMI 2.0 wants forward slashes)"
    if ".." in name.split("/"):
        return "a '..' component"
    if (info.external_attr >> 16) & 0o170000 == 0o120000:
        return "a symbolic link"
    return None


def _check_members(zf: zipfile.ZipFile, path: Path, who: str) -> None:
    """Refuse an FMU whose entries could be extracted outside its folder (zip slip), or whose
    data is corrupt, before anything unpacks it.

    FMPy's extract refuses absolute names and backslashes, and Python's zipfile drops '..'
    components, but libcosim unpacks by itself: with libcosimpy 0.0.6 an entry '../../x' was
    written two levels above its unpack folder, and an absolute entry crashed the process
    (docs/reliability.md).
    """
    for info in zf.infolist():
        why = _unsafe_member(info)
        if why is not None:
            raise ScenarioError(f"{who}{path} is refused: its entry {info.filename!r} has {why} "
                                "and could be extracted outside the FMU's folder")
    try:
        bad = zf.testzip()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError,
            zlib.error) as exc:
        msg = " ".join(str(exc).split())
        raise ScenarioError(f"{who}{path} is corrupt: {msg}") from None
    if bad is not None:
        raise ScenarioError(f"{who}{path} is corrupt: entry {bad!r} fails its CRC check")


def _fmi_version(zf: zipfile.ZipFile) -> str | None:
    """The fmiVersion attribute of modelDescription.xml's root element (XML errors propagate)."""
    from xml.etree.ElementTree import iterparse

    with zf.open("modelDescription.xml") as f:
        for _event, element in iterparse(f, events=("start",)):
            return element.get("fmiVersion")
    return None
