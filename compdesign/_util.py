"""Small shared services: strict and canonical JSON, content hashes, atomic writes,
provenance, and the lazily imported pyplot. Nothing here knows about haptics."""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

#: the folders whose state identifies the code that made a result
_CODE_PATHS = ("compdesign", "problems", "pyproject.toml")


def clean_json(obj: Any) -> Any:
    """``obj`` with numpy scalars as Python numbers and non-finite floats as ``None``."""
    if isinstance(obj, dict):
        return {k: clean_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean_json(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):  # numpy scalars
        return clean_json(obj.item())
    return obj


def fmt(value, spec: str = ".2f", unit: str = "") -> str:
    """A number for a table; ``None``/inf print as ``inf``, NaN as ``-``."""
    if value is None:
        return "inf"
    if isinstance(value, float) and math.isnan(value):
        return "-"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    return f"{value:{spec}}{unit}"


def to_json(obj: Any) -> str:
    """Strict, indented JSON: non-finite floats become ``null``."""
    return json.dumps(clean_json(obj), indent=2, allow_nan=False)


def content_hash(obj: Any) -> str:
    """sha256 (hex) of the canonical JSON of ``obj``: sorted keys, no white space."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write a file atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if mode == "wb" else {"encoding": "utf-8"})) as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def provenance() -> dict:
    """Versions and revision that produced a result (no machine paths)."""
    from compdesign import __version__

    versions = {}
    for name in ("numpy", "scipy", "control", "casadi", "cvxpy"):
        mod = sys.modules.get(name)
        versions[name] = getattr(mod, "__version__", None) if mod else _dist_version(name)
    revision, modified = _git_state()
    return {
        "compdesign": __version__,
        "git_revision": revision,
        "code_modified": modified,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "dependencies": versions,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def _dist_version(name: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _git_state() -> tuple[str | None, bool | None]:
    """The checkout's commit and whether the code (not results) differs from it."""
    here = Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return None, None
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", *_CODE_PATHS],
                                cwd=here, capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None, None
    return out.stdout.strip(), bool(status)


def repo_relative(path: str | Path) -> str:
    """``path`` relative to the working directory when inside it, else its file name only."""
    p = Path(path).resolve()
    try:
        return p.relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.name


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend, imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path, dpi: int = 120) -> Path:
    """Render ``fig`` to PNG, close it and write it atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return write_atomic(path, buf.getvalue())
