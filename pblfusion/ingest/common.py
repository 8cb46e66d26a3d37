"""What every ``ingest`` subcommand does with TRIAL_DIR: open or create it, add files, merge trial.yaml,
validate with the loader, and put the result in place atomically (the old trial, if any, is untouched
when anything fails).

:func:`update_trial` stages a copy of the existing trial (hard links where the file system allows, so
large videos are not copied) in a temporary directory beside it, writes the new files there, merges the
manifest, runs :func:`pblfusion.trial.load_trial` on the staged copy, and only then swaps it in.
"""
from __future__ import annotations

import argparse
import copy
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from pblfusion.trial import Trial, load_trial
from pblfusion.trial.constants import FORMAT, MANIFEST_FILE


def pixel_pair(s: str) -> tuple[float, float]:
    """argparse type of an ``X,Y`` pixel position (e.g. ``--person 540,960``)."""
    try:
        x, y = (float(v) for v in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y pixels, got {s!r}") from None
    return x, y


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def place_file(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Hard-link ``src`` at ``dst``, or copy it (mode 0644) where links are not possible."""
    src, dst = Path(src), Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)
        os.chmod(dst, 0o644)


def merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: mappings merge key by key, everything else in ``update`` replaces.
    A value of None in ``update`` deletes the key."""
    out = copy.deepcopy(dict(base))
    for k, v in update.items():
        if v is None:
            out.pop(k, None)
        elif isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def update_trial(directory: str | os.PathLike, manifest: Mapping[str, Any],
                 write: Callable[[Path], None] | None = None) -> Trial:
    """Add to (or create) the trial at ``directory`` and return it, validated.

    manifest: merged into trial.yaml (see :func:`merge`); a new trial also gets ``format``.
    write: called with the staged trial directory to write the new files into it.
    Raises :class:`pblfusion.trial.TrialError` (nothing changed on disk) when the result is refused.
    """
    target = Path(directory).resolve()
    parent = target.parent
    created = [p for p in [parent, *parent.parents] if not p.exists()]
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.ingest-", dir=parent))
    staged = stage / target.name
    try:
        doc: dict[str, Any] = {"format": FORMAT}
        if target.exists():
            shutil.copytree(target, staged, copy_function=_link_or_copy, symlinks=True)
            if (staged / MANIFEST_FILE).is_file():
                with (staged / MANIFEST_FILE).open(encoding="utf-8") as f:
                    doc = yaml.safe_load(f) or doc
                # the manifest is rewritten, never edited through a shared hard link
                (staged / MANIFEST_FILE).unlink()
        else:
            staged.mkdir()
        if write is not None:
            write(staged)
        doc = merge(doc, manifest)
        tmp = staged / f".{MANIFEST_FILE}.tmp"
        with tmp.open("w", encoding="utf-8") as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None, allow_unicode=True)
        os.chmod(tmp, 0o644)
        os.replace(tmp, staged / MANIFEST_FILE)
        trial = load_trial(staged, warn=True)
        if target.exists():
            old = stage / (target.name + ".old")
            os.rename(target, old)
            try:
                os.rename(staged, target)
            except BaseException:
                os.rename(old, target)
                raise
        else:
            os.rename(staged, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for p in created:
            try:
                p.rmdir()
            except OSError:
                break
        raise
    shutil.rmtree(stage, ignore_errors=True)
    del trial
    return load_trial(target, warn=False)
