"""Parameter declaration with descriptors, shared by the nodes; scene parameters -> core config."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from cbc_ros.resources import config_file, resolve_mesh, share_dir  # noqa: F401  (part of this module's API)

#: Compliance models: a spring block per interface node ('diag', 'block'), or the coupled padding model
#: (moduli of condensed virtual paddings, cbc_ros.core.cbc.padding; output_error only).  The default: 'padding'.
MODELS = ("diag", "block", "padding")
#: Observation layouts (docs/interfaces.md): every ROI node ('nodes'), the ROI's visible surface ('surface':
#: its boundary nodes off the interface), marker points inside the ROI, off the nodes ('markers').
OBSERVE = ("nodes", "surface", "markers")


@dataclass(frozen=True)
class Spec:
    """One parameter: name, default, description, limits.  A default that is an array Parameter.Type
    (``Parameter.Type.STRING_ARRAY``) is an empty array of that type (rclpy cannot infer a type from ``[]``)."""

    name: str
    default: object
    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = True


def _array_type(spec: Spec):
    """The Parameter.Type of an array spec (a list default, or an array type), else None."""
    if isinstance(spec.default, Parameter.Type):
        return spec.default
    if isinstance(spec.default, (list, tuple)) and spec.default:
        return Parameter.Type.from_parameter_value(list(spec.default))
    return None


def _descriptor(spec: Spec, read_only=None) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=spec.description,
                               read_only=spec.read_only if read_only is None else read_only)
    if spec.low is not None:
        if isinstance(spec.default, int) and not isinstance(spec.default, bool):
            desc.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high), step=0)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=float(spec.low),
                                                            to_value=float(spec.high), step=0.0)]
    return desc


class ParameterError(ValueError):
    """A parameter value the node cannot start with (wrong type, out of range, unknown choice)."""


def declare(node, specs) -> dict:
    """Declare every spec on ``node``; returns name -> value.  Every parameter gets a value, so that
    get_parameters (``ros2 param dump``) answers for all: an array spec without a default, or one given
    as ``[]`` in a parameter file (rcl reads that as "not set"), is the empty array of its type.

    An override of the wrong type or out of range raises :class:`ParameterError` naming the parameter
    and the value (rclpy's own exceptions are not ValueErrors).
    """
    values = {}
    for spec in specs:
        array = _array_type(spec)
        try:
            # an array may need setting after the declaration: writable until then (rclpy refuses to set a
            # read-only parameter), read-only as declared afterwards
            p = node.declare_parameter(spec.name, spec.default, _descriptor(spec, False if array else None))
            if array is not None:
                if p.type_ == Parameter.Type.NOT_SET:
                    node.set_parameters([Parameter(spec.name, array, [])])
                desc = _descriptor(spec)
                desc.type = array.value
                node.set_descriptor(spec.name, desc)
                p = node.get_parameter(spec.name)
        except ParameterException as exc:
            text = str(exc).removesuffix(f": {spec.name}")       # rclpy appends the parameter name
            raise ParameterError(f"parameter {spec.name!r} rejected: {text}") from None
        if p.type_ == Parameter.Type.NOT_SET:
            raise ParameterError(f"parameter {spec.name!r} has no value; give one (its default: {spec.default!r})")
        values[spec.name] = p.value
    return values


def choice(values: dict, name: str, allowed) -> str:
    """``values[name]`` if it is one of ``allowed``, else ParameterError naming both."""
    if values[name] not in allowed:
        raise ParameterError(f"parameter {name!r} must be one of {list(allowed)}, got {values[name]!r}")
    return values[name]


def check_estimator_model(estimator: str, model: str) -> None:
    """ParameterError for a combination no estimator fits: the padding model is an output-error fit only."""
    if model == "padding" and estimator != "output_error":
        raise ParameterError(f"parameter 'model' 'padding' (the coupled padding model) needs estimator "
                             f"'output_error', got estimator {estimator!r}; the equation-error fit is node-wise: "
                             f"use model 'diag' or 'block' with it")


def check_estimator_observe(estimator: str, model: str, observe: str, name: str, accepts, partial_names) -> None:
    """ParameterError when the estimator (registry ``name``) cannot take the ``observe`` layout: the
    equation-error fit applies K to the observed field and needs every ROI node.  ``accepts(name)`` says
    whether an estimator takes partial observations; ``partial_names`` lists the node combinations that do."""
    if observe != "nodes" and not accepts(name):
        raise ParameterError(f"parameter 'observe' {observe!r}: estimator {estimator!r} with model {model!r} "
                             f"({name}) needs every ROI node's displacement in each observation and cannot take "
                             f"partial observations; estimators that accept them: {', '.join(partial_names)}")


def follow(node, attributes: dict) -> None:
    """Keep ``node.<attribute>`` equal to its writable parameter (ranges are checked by rclpy first)."""
    def update(params):
        for p in params:
            if p.name in attributes:
                setattr(node, attributes[p.name], p.value)
    node.add_post_set_parameters_callback(update)


SCENE = [
    Spec("scene.mesh_file", "", "mesh file (meshio): absolute, or relative to the working directory or to "
         "share/cbc_ros/meshes; empty: a structured box (scene.box_*)"),
    Spec("scene.mesh_scale", 1.0, "factor from mesh file units to metres (1e-3 for mm)", 1e-9, 1e9),
    Spec("scene.label_field", "", "cell data holding the material labels; empty: gmsh:physical, else material, "
         "else all cells 1"),
    Spec("scene.box_lengths", [0.14, 0.14, 0.16], "box edge lengths (m) when no mesh file is given"),
    Spec("scene.box_divisions", [14, 14, 16], "box cells per axis when no mesh file is given"),
    Spec("scene.material_labels", [1], "cell labels with a material (same order as the moduli)"),
    Spec("scene.youngs_modulus", [1e4], "Young's modulus per label (Pa)"),
    Spec("scene.poisson_ratio", [0.49], "Poisson's ratio per label"),
    Spec("scene.node_sets", Parameter.Type.STRING_ARRAY, "node sets defined here, added to the mesh file's: "
         "'NAME: KIND ARGS...' with KIND box, halfspace, sphere, boundary (boundary nodes; m), facets FIELD V..., "
         "point_data FIELD V..., set NAME...; 'NAME: not ...' removes (docs/roi_mesh.md)"),
    Spec("scene.fixed_sets", ["min2"], "node sets held at zero displacement (in the full model, or in the ROI)"),
    Spec("scene.roi_only", False, "true: the mesh is the ROI model alone, its interface scene.interface_sets; "
         "false: a full model with the ROI selected by scene.roi_field / scene.roi_box"),
    Spec("scene.interface_sets", Parameter.Type.STRING_ARRAY, "roi_only: node sets where the rest of the body "
         "attaches (the interface)"),
    Spec("scene.roi_field", "", "full model: integer cell-data field marking ROI cells (nonzero); empty: "
         "scene.roi_box"),
    Spec("scene.roi_box", [0.04, 0.04, 0.08, 0.10, 0.10, 0.16], "full model: ROI box lo..., hi... (m)"),
    Spec("scene.plane", "strain", "2D only: 'strain' or 'stress'"),
    Spec("scene.thickness", 1.0, "2D only: thickness (m)", 1e-9, 1e9),
    Spec("scene.up", [0.0], "the scene's vertical (d components, any length; [0.0]: the last coordinate "
         "axis): the ROI frame of the padding model and the baselines' bottom face follow it"),
    Spec("frame_id", "roi", "frame of every cloud (incoming ones are checked against it)"),
    Spec("position_tolerance", 1e-6, "distance (m) within which a point matches a node", 0.0, 1.0),
]
#: The displacement-query rule the server and the scanner share (cbc_ros.ros.msgs.queries.displacements_from_cloud).
SNAP = Spec("snap_distance", 0.005, "displacement queries at points: farthest distance (m) from the point to "
            "the nearest vertex of its element, which gets the prescribed displacement", 0.0, 10.0, read_only=False)


#: Datatype of the float fields of the clouds the server and the scanner send (deformation, roi).
FLOAT_TYPES = {"float32": np.float32, "float64": np.float64}
FLOAT_TYPE = Spec("float_type", "float32", "datatype of every float field (positions and displacements) of the "
                  "deformation, ground_truth and roi clouds: 'float32' (all alike, so sensor_msgs_py's "
                  "read_points_numpy decodes x y z and ux uy uz) or 'float64' (full precision)")


def float_type(values: dict):
    """The numpy type of the declared ``float_type`` parameter (ParameterError for another name)."""
    return FLOAT_TYPES[choice(values, "float_type", FLOAT_TYPES)]


def scene_config(values: dict) -> dict:
    """The core scene configuration (see cbc_ros.core.scene.config) from declared ``scene.*`` values."""
    cfg = {k[len("scene."):]: v for k, v in values.items() if k.startswith("scene.")}
    cfg = {k: (list(v) if isinstance(v, (list, tuple)) or hasattr(v, "tolist") else v) for k, v in cfg.items()}
    if cfg.get("mesh_file"):
        cfg["mesh_file"] = str(resolve_mesh(cfg["mesh_file"]))
    if "up" in cfg and list(cfg["up"]) == [0.0]:
        cfg["up"] = []                                  # the parameter's default: the last coordinate axis
    return cfg


def read_params_file(path) -> dict:
    """The ``/**`` ``ros__parameters`` of a parameter file, ``scene`` flattened to the ``scene.*`` names
    :func:`declare` returns (so :func:`scene_config` builds the scene the nodes build from it)."""
    import yaml                                   # only scripts read parameter files; the nodes get rcl's
    values = dict(yaml.safe_load(Path(path).read_text())["/**"]["ros__parameters"])
    values.update({f"scene.{k}": v for k, v in values.pop("scene", {}).items()})
    return values


def expand(path: str) -> str:
    """``~`` and environment variables expanded."""
    return os.path.expandvars(os.path.expanduser(path))
