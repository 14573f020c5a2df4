"""The stages of softnav, in pipeline order: the only list of them.

Each is one object declaring its config sections, input stages, output, options and
command line (see :mod:`softnav.stages.base`); ``softnav <stage>`` is generated from it
(``COMMANDS``) and ``softnav run`` calls the same object. ``solve``, ``pump-sim`` and
``teleop`` are stages of the same interface that are no pipeline stage (not in ``STAGES``):
they write no cached output, or are interactive.
"""

from __future__ import annotations

from softnav.stages.base import RunContext, Stage, Summary
from softnav.stages.calibrate import CalibrateStage
from softnav.stages.lookup import LookupStage
from softnav.stages.mesh import MeshStage
from softnav.stages.nominal import NominalStage
from softnav.stages.open_loop import OpenLoopStage
from softnav.stages.probe import ProbeStage
from softnav.stages.pump_sim import PumpSimStage
from softnav.stages.report import ReportStage
from softnav.stages.rom import RomStage, TruthRomStage
from softnav.stages.solve import SolveStage
from softnav.stages.sweep import SweepStage, TruthStage
from softnav.stages.teleop import TeleopStage
from softnav.stages.track import TrackStage
from softnav.stages.view import ViewStage

MESH = MeshStage()
SWEEP = SweepStage()
LOOKUP = LookupStage()
TRUTH = TruthStage()
PROBE = ProbeStage()  # the calibration run (issue 13): needs the truth, feeds calibrate
TRACK = TrackStage()
# the feedforward run of the controller's table (track --open-loop), after track
OPEN_LOOP = OpenLoopStage()
# the uncalibrated model's sweep, lookup, closed- and open-loop runs: before calibrate
NOMINAL = NominalStage()
REPORT = ReportStage()
VIEW = ViewStage()  # after track: renders a run (also nameable in a pipeline)
TELEOP = TeleopStage()  # interactive: a command, not in STAGES (as pump-sim)
# probe.h5 -> calibrated config (issue 13): in STAGES after probe, before the controller's sweep
CALIBRATE = CalibrateStage()
ROM = RomStage()  # the reduced model of the sweep (softnav rom); implicit: track's online Jacobian
TRUTH_ROM = TruthRomStage()  # the simulated robot's reduced model; implicit: the rom plant
SOLVE = SolveStage()  # one solve: a command, not in STAGES
PUMP_SIM = PumpSimStage()  # a service: a command, not in STAGES

#: stage name -> stage, in pipeline order
#: pipeline order: the simulated robot (truth) and its calibration run (probe, calibrate)
#: come before the controller's sweep, which then uses the calibrated config
#: (``CalibrateStage.config_output``) when a pipeline names calibrate; ``nominal`` runs
#: before calibrate, so it sees the config as written (the uncalibrated model);
#: the implicit reduced models follow their sweeps: truth_rom (plant.model: rom) and rom
#: (controller.jacobian: online), run only when a stage's ``inputs_for(cfg)`` names them
STAGES: dict[str, Stage] = {
    s.name: s
    for s in (MESH, TRUTH, TRUTH_ROM, PROBE, NOMINAL, CALIBRATE, SWEEP, ROM, LOOKUP, TRACK, OPEN_LOOP, REPORT, VIEW)
}
#: the stages a pipeline or study file may name (implicit ones run when needed)
PIPELINE_STAGES: tuple[str, ...] = tuple(name for name, s in STAGES.items() if not s.implicit)
#: command name -> stage: the commands ``softnav <command>`` (softnav.cli builds each from
#: its stage's declarations), in the order ``softnav --help`` lists them
COMMANDS: dict[str, Stage] = {
    s.command or s.name.replace("_", "-"): s
    for s in (MESH, SOLVE, SWEEP, LOOKUP, CALIBRATE, TRACK, PROBE, PUMP_SIM, REPORT, VIEW, TELEOP, ROM)
}

__all__ = [
    "CALIBRATE",
    "COMMANDS",
    "LOOKUP",
    "MESH",
    "NOMINAL",
    "OPEN_LOOP",
    "PIPELINE_STAGES",
    "PROBE",
    "PUMP_SIM",
    "REPORT",
    "ROM",
    "SOLVE",
    "STAGES",
    "SWEEP",
    "TELEOP",
    "TRACK",
    "TRUTH",
    "TRUTH_ROM",
    "VIEW",
    "RunContext",
    "Stage",
    "Summary",
]
