"""Declare a node's ROS parameters from a typed dataclass (`rodyn_ros.serving.params`) and read them back
validated: descriptors (description, range or choices, read-only) come from the dataclass fields, defaults from
the package's YAML, and what the user passed (`-p`, `--params-file`) is validated once by the dataclass, so
unknown names and wrong types are clear errors instead of being ignored or raising deep inside rclpy.
"""
from __future__ import annotations

from typing import Any, TypeVar

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from ..config import load_yaml
from ..paths import config_path
from ..serving.params import ParamSpec, as_dict, from_ros_yaml, specs, validate

T = TypeVar('T')
ROS_OWN = ('use_sim_time', 'start_type_description_service')   # declared by rclpy itself


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    d = ParameterDescriptor(description=spec.description, read_only=True)   # read once at start-up
    if spec.range is not None and spec.type is float:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.range[0]), to_value=float(spec.range[1]))]
    elif spec.range is not None and spec.type is int:
        d.integer_range = [IntegerRange(from_value=int(spec.range[0]), to_value=int(spec.range[1]), step=1)]
    if spec.choices is not None:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    return d


def given_parameters(node: Node) -> dict[str, Any]:
    """What the user set, from a node created with automatically_declare_parameters_from_overrides=True."""
    return {name: p.value for name, p in node.get_parameters_by_prefix('').items()
            if name not in ROS_OWN and not name.startswith('qos_overrides.')}


def declare_typed(node: Node, cls: type[T], yaml_name: str) -> T:
    """Validate defaults (config/<yaml_name>) + the user's values as `cls`, then declare every field with its
    descriptor and validated value. Raises ParamError (a ValueError)."""
    path = config_path(yaml_name)
    defaults = as_dict(from_ros_yaml(cls, load_yaml(path), str(path)))
    given = given_parameters(node)
    params = validate(cls, {**defaults, **given})
    for spec in specs(cls):
        if spec.name in given:   # declared untyped from the override: declare again, typed and described
            node.undeclare_parameter(spec.name)
        node.declare_parameter(spec.name, getattr(params, spec.name), descriptor(spec), ignore_override=True)
    return params
