"""`PrimvarData`: one primvar's values, checked against a mesh's sizes before anything is authored."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

INTERPOLATIONS = (
    UsdGeom.Tokens.constant,
    UsdGeom.Tokens.uniform,
    UsdGeom.Tokens.vertex,
    UsdGeom.Tokens.varying,
    UsdGeom.Tokens.faceVarying,
)

# numpy dtype kinds we can interpolate or copy element-wise through an edit.
TRANSFERABLE_KINDS = "fiub"
# Where the mesh is read: exporters may write a static mesh as one time sample, which a read at
# the default time misses; the earliest time reads that sample, and the default where there is none.
STATIC_TIME = Usd.TimeCode.EarliestTime()


@dataclass(frozen=True)
class MeshSizes:
    """The element counts a primvar's interpolation refers to."""

    points: int
    faces: int
    face_vertices: int

    def expected(self, interpolation: str) -> int:
        return {
            UsdGeom.Tokens.constant: 1,
            UsdGeom.Tokens.uniform: self.faces,
            UsdGeom.Tokens.vertex: self.points,
            UsdGeom.Tokens.varying: self.points,
            UsdGeom.Tokens.faceVarying: self.face_vertices,
        }[interpolation]


@dataclass
class PrimvarData:
    """A primvar as plain arrays: values (M, elementSize·width…) and optional indices (K,).

    As USD has it, an index picks an element: with elementSize n, index i stands for values
    i·n … i·n + n − 1, and there is one index per element (point, corner, face).

    `values` keeps the exact numpy dtype read from USD so frozen data is re-authored bit-for-bit.
    """

    name: str
    type_name: Sdf.ValueTypeName
    interpolation: str
    element_size: int
    values: np.ndarray
    indices: np.ndarray | None = None

    @property
    def is_indexed(self) -> bool:
        return self.indices is not None

    @property
    def is_transferable(self) -> bool:
        return self.type_name.isArray and self.values.dtype.kind in TRANSFERABLE_KINDS

    def num_elements(self) -> int:
        """Elements this primvar addresses: its indices if indexed, else values / elementSize."""
        if self.indices is not None:
            return int(self.indices.shape[0])
        return int(self.values.shape[0]) // self.element_size

    def num_value_elements(self) -> int:
        """Elements its value array holds (groups of elementSize values)."""
        return int(self.values.shape[0]) // self.element_size

    def check(self, sizes: MeshSizes) -> list[str]:
        """Problems that make this primvar invalid on a mesh of `sizes` (empty when valid)."""
        problems = []
        if self.interpolation not in INTERPOLATIONS:
            return [f"{self.name}: unknown interpolation {self.interpolation!r}"]
        if self.element_size < 1:
            return [f"{self.name}: elementSize {self.element_size} < 1"]
        expected = sizes.expected(self.interpolation)
        if self.indices is not None:
            addressed, needed, what = self.indices.shape[0], expected, "indices"
        else:
            addressed, needed, what = self.values.shape[0], expected * self.element_size, "values"
        if self.interpolation != UsdGeom.Tokens.constant and addressed != needed:
            problems.append(f"{self.name}: {self.interpolation} with elementSize {self.element_size} needs {needed} {what}, has {addressed}")
        if self.indices is not None and self.indices.size:
            low, high = int(self.indices.min()), int(self.indices.max())
            if low < 0 or high >= self.num_value_elements():
                problems.append(f"{self.name}: indices span [{low}, {high}] but there are {self.num_value_elements()} elements "
                                f"of {self.element_size} values")
        return problems

def read_primvar(primvar: UsdGeom.Primvar, time=STATIC_TIME) -> PrimvarData:
    """Snapshot one primvar's values and indices at `time`."""
    value = primvar.Get(time)
    values = np.asarray(value) if value is not None and primvar.GetTypeName().isArray else np.asarray([value], dtype=object)
    indices = primvar.GetIndices(time) if primvar.IsIndexed() else None
    return PrimvarData(
        name=primvar.GetPrimvarName(),
        type_name=primvar.GetTypeName(),
        interpolation=primvar.GetInterpolation(),
        element_size=primvar.GetElementSize(),
        values=values,
        indices=np.asarray(indices, dtype=np.int64) if indices is not None else None,
    )


def read_primvars(mesh: UsdGeom.Mesh) -> dict[str, PrimvarData]:
    """Every primvar with an authored value, keyed by primvar name (without `primvars:`)."""
    api = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    return {pv.GetPrimvarName(): read_primvar(pv) for pv in api.GetPrimvarsWithValues()}


def vt_array(type_name: Sdf.ValueTypeName, values: np.ndarray):
    """A Vt array of `type_name` holding `values` without a round trip through Python floats."""
    cls = type_name.type.pythonClass
    if type_name.isArray and hasattr(cls, "FromNumpy"):
        return cls.FromNumpy(np.ascontiguousarray(values))
    return cls(values.tolist()) if type_name.isArray else values[0]


def vt_int_array(values: np.ndarray) -> Vt.IntArray:
    return Vt.IntArray.FromNumpy(np.ascontiguousarray(values, dtype=np.int32))
