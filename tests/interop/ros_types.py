"""ROS 2 message types for the independent peers, taken from the .msg definitions (never from the Rust code):
rosbags' typestore (ROS 2 jazzy + msg/msg/*.msg) gives the field definitions, and Cyclone DDS IdlStruct classes
with ROS naming (`pkg::msg::dds_::Type_`) are generated from them."""
import dataclasses
import types
from pathlib import Path

import cyclonedds.idl._machinery as machinery
import cyclonedds.idl.types as t
from cyclonedds.idl import IdlStruct
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype

ROOT = Path(__file__).resolve().parents[2]
PRIMS = {
    "bool": bool, "byte": t.uint8, "char": t.uint8, "uint8": t.uint8, "int8": t.int8, "uint16": t.uint16,
    "int16": t.int16, "uint32": t.uint32, "int32": t.int32, "uint64": t.uint64, "int64": t.int64,
    "float32": t.float32, "float64": t.float64, "string": str,
}


def typestore():
    ts = get_typestore(Stores.ROS2_JAZZY)
    add = {}
    for f in sorted((ROOT / "msg" / "msg").glob("*.msg")):
        add.update(get_types_from_msg(f.read_text(), f"endfuser_msgs/msg/{f.stem}"))
    ts.register(add)
    return ts


class IdlTypes:
    """Cyclone classes built on demand from the typestore's field definitions."""

    def __init__(self, ts):
        self.ts = ts
        self.classes = {}

    def _field(self, desc):
        kind, arg = desc
        if kind == Nodetype.BASE:
            return PRIMS[arg[0]]
        if kind == Nodetype.NAME:
            return self.get(arg)
        if kind == Nodetype.ARRAY:
            sub, n = arg
            return t.array[self._field(sub), n]
        if kind == Nodetype.SEQUENCE:
            sub, _ = arg
            return t.sequence[self._field(sub)]
        raise ValueError(desc)

    def get(self, name):
        if name in self.classes:
            return self.classes[name]
        _, fields = self.ts.fielddefs[name]
        pkg, _, typ = name.split("/")
        ann = {fname: self._field(desc) for fname, desc in fields}
        if not ann:  # empty messages carry one uint8 on the wire
            ann = {"structure_needs_at_least_one_member": t.uint8}
        cls = types.new_class(typ, (IdlStruct,), {"typename": f"{pkg}::msg::dds_::{typ}_"}, lambda ns: ns.update({"__annotations__": ann}))
        cls = dataclasses.dataclass(cls)
        # uint8[] as bytes: identical wire bytes, ~10× faster than element-wise (ros2.md §4).
        for fname, desc in fields:
            if desc[0] == Nodetype.SEQUENCE and desc[1][0] == (Nodetype.BASE, ("uint8", 0)):
                cls.__idl__.populate()
                cls.__idl__.v1_machine.members_machines[fname] = machinery.BytesMachine()
                cls.__idl__.v2_machine.members_machines[fname] = machinery.BytesMachine()
        self.classes[name] = cls
        return cls
