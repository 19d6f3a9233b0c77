"""The immutable scene model that ``parse_cfg`` returns (SPEC section 1).

Pure Python: importing it loads neither Mitsuba nor JAX. Vectors are tuples of
floats. Optional attributes that the file left out are ``None`` (``ka`` then
follows ``kd``, cell by cell on a checker).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Image:
    width: int
    height: int


@dataclass(frozen=True)
class Camera:
    eye: Vec3
    lookat: Vec3
    up: Vec3
    fovy: float  # vertical field of view, degrees


@dataclass(frozen=True)
class PointLight:
    position: Vec3
    intensity: RGB
    falloff: Literal["none", "inverse_square"] = "none"


@dataclass(frozen=True)
class DirectionalLight:
    direction: Vec3  # unit vector, the direction the light travels
    intensity: RGB


Light = PointLight | DirectionalLight


@dataclass(frozen=True)
class Checker:
    """A checkerboard: cells of side ``size`` alternate between the base colour and ``color2``."""

    color2: RGB
    size: float


@dataclass(frozen=True)
class Diffuse:
    name: str
    kd: RGB
    ka: RGB | None = None
    checker: Checker | None = None  # kd2 / check_size

    type = "diffuse"


@dataclass(frozen=True)
class BlinnPhong:
    name: str
    kd: RGB
    ks: RGB
    shininess: float
    ka: RGB | None = None
    checker: Checker | None = None

    type = "blinn_phong"


@dataclass(frozen=True)
class PerfectSpecular:
    name: str
    kr: RGB

    type = "perfect_specular"


@dataclass(frozen=True)
class SpecularRefraction:
    name: str
    eta: float

    type = "specular_refraction"


@dataclass(frozen=True)
class Emissive:
    name: str
    radiance: RGB
    checker: Checker | None = None  # radiance2 / check_size

    type = "emissive"


Material = Diffuse | BlinnPhong | PerfectSpecular | SpecularRefraction | Emissive
MATERIAL_TYPES = ("diffuse", "blinn_phong", "perfect_specular", "specular_refraction", "emissive")


@dataclass(frozen=True)
class Sphere:
    center: Vec3
    radius: float
    material: str

    kind = "sphere"


@dataclass(frozen=True)
class Plane:
    point: Vec3
    normal: Vec3  # unit front normal
    material: str

    kind = "plane"


@dataclass(frozen=True)
class Quad:
    corner: Vec3
    edge1: Vec3
    edge2: Vec3
    material: str

    kind = "quad"


@dataclass(frozen=True)
class Triangle:
    v0: Vec3
    v1: Vec3
    v2: Vec3
    material: str

    kind = "triangle"


Object = Sphere | Plane | Quad | Triangle


@dataclass(frozen=True)
class Scene:
    """A parsed .cfg scene. ``materials`` keeps file order; names are unique."""

    image: Image
    camera: Camera
    background: RGB = (0.0, 0.0, 0.0)
    ambient: RGB = (0.0, 0.0, 0.0)
    max_depth: int = 5
    lights: tuple[Light, ...] = ()
    materials: tuple[Material, ...] = ()
    objects: tuple[Object, ...] = ()
    filename: str | None = field(default=None, compare=False)

    def material(self, name: str) -> Material:
        """The material called ``name``; KeyError if there is none."""
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(name)

    def material_of(self, obj: Object) -> Material:
        return self.material(obj.material)

    @property
    def material_types(self) -> frozenset[str]:
        """Types of the materials that objects actually use."""
        return frozenset(self.material(o.material).type for o in self.objects)
