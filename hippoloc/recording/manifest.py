"""The manifest of a live recording: the directory ``hippoloc localize --live --record``
fills is a dataset (docs/dataset-format.md) from its first second."""

from __future__ import annotations

from pathlib import Path


def write_live_manifest(directory: Path, tank_path: Path, tank, with_iq: bool, audio_rate_hz: float | None,
                        plane_depth_m: float, audio_start_s: float = 0.0) -> None:
    """The recording directory is a dataset from the start (docs/dataset-format.md): a crash
    leaves something `hippoloc replay` reads up to the recorders' last flush. Rewritten at the
    end of a run with both inputs, with the audio's start relative to the I/Q's."""
    import shutil

    import tomli_w

    from ..atomic import atomic_path

    if not (directory / "tank.toml").exists():
        shutil.copyfile(tank_path, directory / "tank.toml")
    manifest = {"format_version": 1, "name": f"live-{directory.name}",
                "description": "recorded by hippoloc localize --live", "tank": "tank.toml"}
    if with_iq:
        manifest["iq"] = {"path": "em.sigmf-meta", "format": "sigmf"}
    if audio_rate_hz:
        manifest["audio"] = {"path": "audio.wav", "sample_rate_hz": float(audio_rate_hz),
                             "medium": tank.acoustic.receiver.medium, "start_s": float(audio_start_s)}
    manifest["estimation"] = {"dimensions": 2, "plane_depth_m": plane_depth_m}
    from .. import __version__

    manifest["provenance"] = {"made_by": "hippoloc localize --live", "hippoloc_version": __version__}
    with atomic_path(directory / "dataset.toml") as tmp:
        tmp.write_text(tomli_w.dumps(manifest))
