"""Paths of jobs: sequences confined to the configured roots (no `..`, no symlink that leads out), and the
artifacts a job's folder holds."""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from lidarplace.service.errors import Forbidden, Unprocessable


def confined(raw: str, roots: list[Path], what: str = "sequence") -> Path:
    """The resolved path of `raw` (absolute, or relative to the first root) if it lies inside a root."""
    if not raw or "\x00" in raw:
        raise Unprocessable(f"{what}: expected a path under {', '.join(map(str, roots))}")
    if ".." in PurePosixPath(raw).parts:
        raise Forbidden(f"{what} {raw!r}: '..' is not allowed; expected a path under {', '.join(map(str, roots))}")
    candidate = Path(raw) if Path(raw).is_absolute() else roots[0] / raw
    try:
        resolved = candidate.resolve(strict=True)
    except (FileNotFoundError, NotADirectoryError):
        raise Unprocessable(f"{what} {raw!r}: no such file or folder under the job roots") from None
    if not any(resolved.is_relative_to(root) for root in roots):
        raise Forbidden(f"{what} {raw!r} resolves to {resolved}, outside the job roots "
                        f"{', '.join(map(str, roots))} (setting LIDARPLACE_JOB_ROOTS)")
    return resolved


WORKER_LOG = "worker.log"  # the job worker's own output, beside the artifacts but not one of them


def artifact_names(folder: Path) -> list[str]:
    """The files of a job's folder that are its artifacts, relative to it, sorted."""
    if not folder.is_dir():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() and not p.is_symlink() and p.name != WORKER_LOG)
