"""The class map: the object types of OPV2V / V2XSet / OPV2V-H / V2X-Real and DAIR-V2X folded into
hydra-env's three classes ``0 vehicle, 1 pedestrian, 2 truck`` (V2X-Real's super-classes).

| hydra-env class | dataset types (case-insensitive) |
| --- | --- |
| vehicle (0) | Car, Vehicle, PoliceCar, LongVehicle, Sedan, SUV, Taxi |
| pedestrian (1) | Pedestrian, Child, RoadWorker, Scooter, ScooterRider, Bicycle, BicycleRider, Cyclist, Motorcycle, MotorcycleRider (and V2X-Real's MotorcyleRider), Motorcyclist, Tricyclist, Barrowlist, Rider |
| truck (2) | Truck, Van, Bus, ConcreteTruck, TrashCan, FireTruck, Ambulance |
| ignored | TrafficCone, Barrier, Dontcare, Unknown, Misc |

OPV2V and V2XSet list only vehicles and give no type: an object without ``obj_type`` is a vehicle.
Two-wheelers and their riders go with pedestrians (V2X-Real's grouping; their boxes are
pedestrian-sized). An ignored type is dropped from the frame (not ground truth, no hit id); any
other name is an error naming the file, the object and the value, so that no class is lost
silently. The exporters write ``Car``, ``Pedestrian`` and ``Truck``.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Mapping

__all__ = ["CLASS_MAP", "EXPORT_TYPES", "IGNORED_TYPES", "UNLABELED_CLASS", "label_of"]

_GROUPS = {
    0: ("car", "vehicle", "policecar", "longvehicle", "sedan", "suv", "taxi"),
    1: ("pedestrian", "child", "roadworker", "scooter", "scooterrider", "bicycle", "bicyclerider", "cyclist", "motorcycle",
        "motorcyclerider", "motorcylerider", "motorcyclist", "tricyclist", "barrowlist", "rider"),
    2: ("truck", "van", "bus", "concretetruck", "trashcan", "firetruck", "ambulance"),
}

CLASS_MAP: Mapping[str, int] = MappingProxyType({name: label for label, names in _GROUPS.items() for name in names})
"""Lower-case dataset type -> hydra-env label."""

IGNORED_TYPES: frozenset[str] = frozenset({"trafficcone", "barrier", "dontcare", "unknown", "misc"})
"""Lower-case types that are not objects to detect (dropped)."""

UNLABELED_CLASS = 0
"""Label of an object without a type (OPV2V / V2XSet list vehicles only)."""

EXPORT_TYPES: tuple[str, ...] = ("Car", "Pedestrian", "Truck")
"""Type names the exporters write, by label."""


def label_of(obj_type: object) -> int | None:
    """hydra-env label of a dataset type (None: ignored; ``KeyError`` for an unknown name,
    ``TypeError`` for a non-string); ``obj_type`` None means untyped, a vehicle."""
    if obj_type is None:
        return UNLABELED_CLASS
    if not isinstance(obj_type, str):
        raise TypeError(f"object type must be a string; got {obj_type!r}")
    key = obj_type.strip().replace("_", "").replace(" ", "").lower()
    if key in IGNORED_TYPES:
        return None
    return CLASS_MAP[key]
