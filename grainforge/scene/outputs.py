"""Every output a scene can ask for: the stage that makes it and its file name in the output folder."""

from __future__ import annotations

__all__ = ["OUTPUTS", "SETTLE_OUTPUTS"]

#: output name -> (stage, file name in OUTPUT)
OUTPUTS: dict[str, tuple[str, str]] = {
    "labels": ("segment", "labels.tif"),
    "binary": ("segment", "binary.tif"),
    "descriptors": ("segment", "grains.csv"),
    "sample": ("segment", "sample.npz"),
    "figure": ("report", "sample.png"),
    "pack": ("generate", "pack_labels.tif"),
    "pack_data": ("generate", "pack.npz"),
    "seams": ("generate", "seams.tif"),
    "pack_figure": ("report", "pack.png"),
    "bodies": ("bodies", "bodies.npz"),
    "clumps": ("bodies", "yade"),
    "templates": ("bodies", "liggghts"),
    "meshes": ("bodies", "meshes"),
    "body_errors": ("bodies", "body_errors.csv"),
    "settled": ("settle", "settled.npz"),
    "settled_pack": ("settle", "settled_labels.tif"),
    "settled_figure": ("settle", "settled.png"),
    "wall_profile": ("settle", "wall_profile.png"),
    "settle_log": ("settle", "settle.log"),
    "settled_clumps": ("settle", "yade_settled"),
    "check": ("check", "check.json"),
    "flow": ("flow", "flow.json"),
    "defects": ("mismatch", "defects.csv"),
    "error_map": ("mismatch", "error_map.tif"),
    "refined_pack": ("refine", "refined_labels.tif"),
    "repairs": ("refine", "repairs.json"),
    "yade_deck": ("export", "yade_deck"),
    "liggghts_deck": ("export", "liggghts_deck"),
    "lammps_deck": ("export", "lammps_deck"),
    "vtk": ("export", "vtk"),
    "study": ("study", "study.json"),
    "study_curve": ("study", "study.csv"),
    "study_figure": ("study", "study.png"),
    "study_deck": ("study", "study_deck"),
    "summary": ("", "summary.json"),
    "report": ("", "report.md"),  # the page, written after every stage (with report/ of its pictures)
}

#: outputs that make a scene settle (the settle stage's own, and the check of the settled pack)
SETTLE_OUTPUTS = tuple(o for o, (stage, _) in OUTPUTS.items() if stage in ("settle", "check"))
