"""Virtual camera, FOV selection, Jacobian fit, QP inverse kinematics and the control step."""

from softnav.control.camera import VirtualCamera, project_points
from softnav.control.controller import Controller, ControllerParams, StepResult, controller_params
from softnav.control.fov import FovSelection, select_neighbours
from softnav.control.ik import IKParams, IKResult, OsqpWorkspace, solve_ik
from softnav.control.jacobian import JacobianFit, analytic_jacobian, fit_jacobian, interpolate_sensitivities
from softnav.control.operator import joystick_command

__all__ = [
    "Controller",
    "ControllerParams",
    "FovSelection",
    "IKParams",
    "IKResult",
    "JacobianFit",
    "OsqpWorkspace",
    "StepResult",
    "VirtualCamera",
    "analytic_jacobian",
    "controller_params",
    "fit_jacobian",
    "interpolate_sensitivities",
    "joystick_command",
    "project_points",
    "select_neighbours",
    "solve_ik",
]
