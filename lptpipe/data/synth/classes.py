"""General class indices (category.json `index`) that the synthetic world paints, by name.

They are looked up in manifests/taxonomy.toml, so the generator and the rest of lptpipe agree on them.
"""

from __future__ import annotations

from lptpipe.taxonomy import load_taxonomy

_T = load_taxonomy()
_g = _T.general_index

NOISE = _g("noise")
ANIMAL = _g("animal")
ADULT = _g("human.pedestrian.adult")
CHILD = _g("human.pedestrian.child")
CONSTRUCTION_WORKER = _g("human.pedestrian.construction_worker")
PERSONAL_MOBILITY = _g("human.pedestrian.personal_mobility")
POLICE_OFFICER = _g("human.pedestrian.police_officer")
STROLLER = _g("human.pedestrian.stroller")
WHEELCHAIR = _g("human.pedestrian.wheelchair")
BARRIER = _g("movable_object.barrier")
DEBRIS = _g("movable_object.debris")
PUSHABLE_PULLABLE = _g("movable_object.pushable_pullable")
TRAFFIC_CONE = _g("movable_object.trafficcone")
BICYCLE_RACK = _g("static_object.bicycle_rack")
BICYCLE = _g("vehicle.bicycle")
BUS_BENDY = _g("vehicle.bus.bendy")
BUS_RIGID = _g("vehicle.bus.rigid")
CAR = _g("vehicle.car")
CONSTRUCTION_VEHICLE = _g("vehicle.construction")
AMBULANCE = _g("vehicle.emergency.ambulance")
POLICE_CAR = _g("vehicle.emergency.police")
MOTORCYCLE = _g("vehicle.motorcycle")
TRAILER = _g("vehicle.trailer")
TRUCK = _g("vehicle.truck")
DRIVEABLE = _g("flat.driveable_surface")
OTHER_FLAT = _g("flat.other")
SIDEWALK = _g("flat.sidewalk")
TERRAIN = _g("flat.terrain")
MANMADE = _g("static.manmade")
STATIC_OTHER = _g("static.other")
VEGETATION = _g("static.vegetation")
EGO = _g("vehicle.ego")

STUFF_START = _T.stuff_start_general_index
GENERAL_NAMES = _T.general_names
GENERAL_TO_CHALLENGE = _T.general_to_challenge


def is_thing(general_index: int) -> bool:
    """Thing categories get boxes and instance ids (devkit: 0 < index < STUFF_START_CLASS_ID)."""
    return 0 < general_index < STUFF_START
