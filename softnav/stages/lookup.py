"""Stage ``lookup``: sweep.h5 + the cavity section -> lookup.h5 (targeting points, paper eq. 3).

The targets are the sweep's samples, or with ``lookup.points_per_axis`` the table's
interpolant (softnav.lookup.interp) resampled at that density; lookup.h5 /nodes keeps the
sweep's samples, from which every reader builds the interpolant."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav.config import Config
from softnav.errors import InputError
from softnav.stages.base import Flag, RunContext, Stage, Summary, config_files, flags, need

__all__ = ["LookupStage", "LookupSummary", "check_holds_robot"]

log = logging.getLogger(__name__)


def check_holds_robot(cfg: Config, cavity) -> None:
    """Refuse a mesh cavity (``cavity.mesh_file``) that does not hold the robot at rest (and
    the simulated robot, ``plant.robot``) with ``REST_CLEARANCE_MM`` around it; a sphere is
    checked exactly when the config loads (softnav.config ``Config._cavity_holds_robot``)."""
    from softnav.config import REST_CLEARANCE_MM
    from softnav.geometry.cavity import rest_clearance_mm

    if cfg.cavity.shape != "mesh":
        return
    for key, robot in (("robot", cfg.robot), ("plant.robot", cfg.plant.robot)):
        if robot is None:
            continue
        g = robot.geometry
        gap = rest_clearance_mm(cavity, g.length_mm, g.outer_radius_mm)
        if gap < REST_CLEARANCE_MM:
            raise InputError(
                f"cavity.mesh_file = {cfg.cavity.mesh_file!r}: does not hold {key} at rest with "
                f"{REST_CLEARANCE_MM:g} mm clearance (base at z = 0, length_mm = {g.length_mm}, outer_radius_mm = "
                f"{g.outer_radius_mm}: {'clearance' if gap >= 0 else 'outside by'} {abs(gap):.3g} mm)"
            )


@dataclass(frozen=True)
class LookupSummary(Summary):
    """A table: how many of its ``samples`` hit the cavity surface, miss it (tip inside,
    axis misses S), have their tip outside the cavity or did not converge; ``cavity_sha256``
    the cavity the targets were cast on."""

    name: str
    samples: int
    hits: int
    misses: int
    outside: int
    not_converged: int
    cavity_sha256: str

    def line(self) -> str:
        """The sample count and the hit, miss, outside and not-converged counts."""
        return (
            f"{self.name}: {self.samples} samples, {self.hits} hits, {self.misses} misses, "
            f"{self.outside} outside, {self.not_converged} not converged -> {self.output}"
        )


class LookupStage(Stage):
    """Each sample's tip axis cast onto the cavity surface S (the sweep's samples, or the
    interpolant's at ``lookup.points_per_axis``)."""

    name = "lookup"
    output = "lookup.h5"
    #: the calibrated registration carries the model into the tracker (lab) frame, where
    #: the cavity is known (softnav.control.registration)
    sections = ("cavity", "lookup", "calibrate.registration_rotation_deg", "calibrate.registration_translation_mm")
    inputs = ("sweep",)

    command_help = "Targeting points: each sample's tip axis intersected with the cavity surface."
    config_help = "Config YAML (cavity: sphere or STL/OBJ/PLY mesh)."
    input_flags = flags(sweep=Flag(("--sweep",), "sweep.h5 of the controller's model.", ...))
    output_flag = Flag(("-o", "--output"), "Output lookup.h5 (the table F and targets s_i).", ...)

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``cavity.mesh_file`` of a mesh cavity: the targets are cast on it."""
        return config_files(cfg, ("cavity.mesh_file",), base_dir)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> LookupSummary:
        """Carry the samples of ``inputs["sweep"]`` into the tracker frame (the config's
        registration), cast each tip axis onto the cavity and write lookup.h5.

        Raises
        ------
        InputError
            A sweep file without the attributes the table records, or a mesh cavity that
            does not hold the robot at rest (:func:`check_holds_robot`).
        """
        from softnav.geometry.cavity import cavity_from_config
        from softnav.io import schema
        from softnav.lookup.targets import CARRIED, compute_targets, samples_sha256, summarise

        sweep_path = need(inputs, "sweep", self.name)
        sweep = schema.read_sweep(sweep_path)
        cavity = cavity_from_config(cfg.cavity, ctx.base_dir)
        check_holds_robot(cfg, cavity)
        for key in ("config_sha256", "mesh_sha256", "u_max_kpa", "n_chambers"):
            if key not in sweep.attrs:
                raise InputError(f"{sweep_path}: sweep file lacks attribute {key!r}")
        from softnav.control.registration import Registration

        # the model's samples in the frame of the cavity: the tracker's (identity unless calibrated)
        lab = Registration.from_config(cfg).model_to_lab(sweep.samples)
        nodes = {name: np.asarray(lab[name]) for name in schema.LOOKUP_NODE_FIELDS}
        if cfg.lookup.points_per_axis is not None:
            # the targets from the interpolant of the sweep's samples, at the lookup's density
            from softnav.lookup.interp import resample

            n = cfg.lookup.points_per_axis
            try:
                lab = resample(lab, n)
            except ValueError as exc:
                raise InputError(f"{sweep_path}: lookup.points_per_axis = {n}: {exc}") from None
        flags = compute_targets(lab, cavity)
        samples = {name: np.asarray(lab[name]) for name in CARRIED}
        samples.update({k: np.asarray(lab[k]) for k in schema.COMPLIANCE_FIELDS if lab.get(k) is not None})
        samples.update(flags)
        attrs = {
            "config_sha256": self.config_sha256(cfg),
            "cavity_json": json.dumps(cavity.describe(), sort_keys=True),
            "cavity_sha256": cavity.sha256(),
            "sweep_config_sha256": str(sweep.attrs["config_sha256"]),
            "sweep_mesh_sha256": str(sweep.attrs["mesh_sha256"]),
            "sweep_samples_sha256": samples_sha256(samples),
            "u_max_kpa": float(sweep.attrs["u_max_kpa"]),
            "n_chambers": int(sweep.attrs["n_chambers"]),
        }
        output = Path(output)
        output.parent.mkdir(parents=True, exist_ok=True)
        schema.write_lookup(output, schema.LookupData(samples=samples, attrs=attrs, nodes=nodes))
        counts = summarise(flags, samples["converged"])
        log.info("lookup: %s -> %s", counts, output)
        return LookupSummary(output=output, name=cfg.name, cavity_sha256=str(attrs["cavity_sha256"]), **counts)
