"""The second step of the export: an exported folder compiled by the system's C compiler into a shared library.

DAQP's sources, the same in every exported folder, are compiled once per
compiler, precision and flags into object files kept in the temporary folder
(:func:`daqp_objects`); a controller then compiles its own
``pam_controller.c`` and links them: about 0.2 s instead of 4.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ARENA_FLAGS", "compile_controller", "daqp_objects", "is_single"]

ARENA_FLAGS = ("-DPAM_STATIC_ARENA", "-Dmalloc=pam_arena_malloc", "-Dcalloc=pam_arena_calloc", "-Dfree=pam_arena_free")
"""The embedded build's flags: DAQP's allocations (all in ``pam_init``) come from a static arena, and nothing links the heap."""
_FLAGS = ("-O2", "-fPIC", "-std=c99", "-Wall", "-Werror=implicit-function-declaration")


def is_single(folder: str | Path) -> bool:
    """Whether an exported folder is single precision (its ``pam_config.h`` says ``PAM_SINGLE 1``).

    Parameters
    ----------
    folder : str or Path

    Returns
    -------
    bool
    """
    return "#define PAM_SINGLE 1" in (Path(folder) / "pam_config.h").read_text()


def _run(command: Sequence[str], what: Path) -> None:
    done = subprocess.run(list(command), capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"compiling {what} failed ({' '.join(command[:3])} ...):\n{done.stderr.strip()}")


def daqp_objects(folder: str | Path, compiler: str, flags: Sequence[str]) -> list[Path]:
    """DAQP's object files for an exported folder's ``daqp/``, compiled once per sources, compiler and flags.

    Kept in ``<tmp>/pam-daqp-<digest>/``, made whole in a folder of its own
    and renamed into place, so processes that compile at once share it.

    Parameters
    ----------
    folder : str or Path
        An exported folder with ``daqp/``.
    compiler : str
    flags : sequence of str
        Every flag the objects are compiled with (precision, arena).

    Returns
    -------
    list of Path

    Raises
    ------
    RuntimeError
        If the compiler fails (its message).
    """
    daqp = Path(folder) / "daqp"
    sources = sorted((daqp / "src").glob("*.c"))
    digest = hashlib.sha256(" ".join([compiler, *flags]).encode())
    for path in [*sources, *sorted((daqp / "include").glob("*.h"))]:
        digest.update(path.name.encode() + path.read_bytes())
    cache = Path(tempfile.gettempdir()) / f"pam-daqp-{digest.hexdigest()[:16]}"
    objects = [cache / f"{source.stem}.o" for source in sources]
    if all(path.is_file() for path in objects):
        return objects
    staging = Path(tempfile.mkdtemp(prefix=f"{cache.name}-", dir=cache.parent))
    for source in sources:
        _run([compiler, *flags, f"-I{daqp / 'include'}", "-c", str(source), "-o", str(staging / f"{source.stem}.o")], source)
    try:
        os.rename(staging, cache)
    except OSError:  # another process made it first: theirs is the same
        for path in staging.iterdir():
            path.unlink()
        staging.rmdir()
    return objects


def compile_controller(
    folder: str | Path,
    output: str | Path | None = None,
    *,
    compiler: str = "cc",
    static_arena: bool = False,
    arena_bytes: int | None = None,
) -> Path:
    """Compile an exported folder into a shared library (for :class:`~controllers.export.CPolicy` and the tests).

    Parameters
    ----------
    folder : str or Path
        An :func:`~controllers.export.export_c` folder.
    output : str or Path, optional
        The library's path (default: ``folder/libpam_controller.so``).
    compiler : str
        The C compiler.
    static_arena : bool
        The embedded build (:data:`ARENA_FLAGS`): one state, no heap.
    arena_bytes : int, optional
        The arena's size (``PAM_ARENA_BYTES``, default 8192).

    Returns
    -------
    Path

    Raises
    ------
    RuntimeError
        If the compiler fails: the message holds its output.
    """
    folder = Path(folder)
    output = Path(output) if output is not None else folder / "libpam_controller.so"
    flags = [
        *_FLAGS, *(["-DDAQP_SINGLE_PRECISION"] if is_single(folder) else []), *(ARENA_FLAGS if static_arena else ()),
        *([f"-DPAM_ARENA_BYTES={int(arena_bytes)}"] if arena_bytes is not None else []),
    ]  # fmt: skip
    objects = daqp_objects(folder, compiler, flags) if (folder / "daqp").is_dir() else []
    includes = [f"-I{folder}", f"-I{folder / 'daqp' / 'include'}"]
    command = [
        compiler,
        *flags,
        "-shared",
        *includes,
        str(folder / "pam_controller.c"),
        *map(str, objects),
        "-o",
        str(output),
        "-lm",
    ]
    _run(command, folder)
    return output
