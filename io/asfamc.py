"""Acclaim ASF skeletons and AMC motions, as the CMU motion-capture database writes them.

An ASF file describes a skeleton: units, the root, one ``begin``/``end``
block per bone (direction, length, local axis, degrees of freedom, limits)
and the parent/child hierarchy. An AMC file holds the motion: numbered
frames, each with one ``bone value value ...`` line per bone that has
degrees of freedom.

Conventions
-----------
* Comments start with ``#`` and run to the end of the line; CRLF and LF line
  endings are both accepted; line numbers in errors are 1-based.
* Channels are ``root.<axis>`` in the root's ``order``, then each bone's dofs
  in **bonedata order** (bones without dofs contribute nothing), e.g.
  ``lfemur.rx lfemur.ry lfemur.rz``.
* Angles come out in degrees. An AMC's own ``:DEGREES``/``:RADIANS`` keyword
  decides the unit of its values, because it describes those values; only
  when the AMC has neither keyword is the ASF's ``:units angle`` used.
  Skeleton angles (``axis``, root ``orientation``, rotation ``limits``) are
  converted to degrees when the ASF says ``angle rad``.
* ``rotation_orders``: the root's from its ``axis`` (``XYZ`` -> ``"xyz"``,
  i.e. ``R = Rz @ Ry @ Rx``), a bone's from its rotation dofs in dof order
  (``dof rx rz`` -> ``"xz"``).
* Translations stay in ASF length units; ``length_unit_m`` is
  ``0.0254 / length`` (CMU ``length 0.45``: metres = value * 2.54 / 100 / 0.45).
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from motiond.errors import MocapFormatError, SpecError
from motiond.io._textio import (
    ROTATION_AXES,
    parse_float,
    parse_floats,
    read_lines,
    strip_comment,
)
from motiond.models.motion import Motion

__all__ = ["Bone", "Root", "Skeleton", "find_asf", "load_amc", "read_amc", "read_asf"]

#: Degrees of freedom a bone may have (Acclaim ``dof`` names).
BONE_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz", "l")
_ROOT_DOFS = ("tx", "ty", "tz", "rx", "ry", "rz")
_ANGLE_UNITS = {
    "deg": "deg",
    "degree": "deg",
    "degrees": "deg",
    "rad": "rad",
    "radian": "rad",
    "radians": "rad",
}
_LIMIT_PAIR = re.compile(r"\(\s*(\S+?)\s+(\S+?)\s*\)")

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Bone:
    """One ``begin``/``end`` block of an ASF ``:bonedata`` section.

    Parameters
    ----------
    name : str
        Bone name, unique within the skeleton.
    id : int or None
        The ``id`` line, when present.
    direction : (3,) tuple of float
        Direction of the bone in the world frame of the reference pose.
    length : float
        Bone length, in ASF length units.
    axis : (3,) tuple of float
        Orientation of the bone's local frame, in degrees.
    axis_order : str
        Order of ``axis`` (``"xyz"`` for ``axis 0 0 20 XYZ``).
    dofs : tuple of str
        Degrees of freedom in file order, each one of :data:`BONE_DOFS`;
        empty for a bone without a ``dof`` line.
    limits : tuple of (lo, hi) pairs
        One pair per dof (rotation limits in degrees), or empty when the
        block has no ``limits``.
    """

    name: str
    id: int | None
    direction: Vec3
    length: float
    axis: Vec3
    axis_order: str
    dofs: tuple[str, ...]
    limits: tuple[tuple[float, float], ...]

    @property
    def rotation_order(self) -> str:
        """The rotation dofs in dof order (``dof rx rz`` -> ``"xz"``); may be empty."""
        return "".join(d[1] for d in self.dofs if d in ROTATION_AXES)

    @property
    def offset(self) -> Vec3:
        """``direction * length``: where the bone ends relative to where it starts."""
        dx, dy, dz = self.direction
        return (dx * self.length, dy * self.length, dz * self.length)


@dataclass(frozen=True)
class Root:
    """The ASF ``:root`` section.

    Parameters
    ----------
    order : tuple of str
        The root's channels in AMC order, e.g. ``("tx", "ty", "tz", "rx", "ry", "rz")``.
    axis_order : str
        Rotation order from ``axis`` (``XYZ`` -> ``"xyz"``).
    position : (3,) tuple of float
        Root position of the reference pose, in ASF length units.
    orientation : (3,) tuple of float
        Root orientation of the reference pose, in degrees.
    """

    order: tuple[str, ...]
    axis_order: str
    position: Vec3
    orientation: Vec3


@dataclass(frozen=True)
class Skeleton:
    """An Acclaim ASF skeleton.

    Parameters
    ----------
    name : str
        The ``:name`` line (``VICON`` for CMU).
    version : str
        The ``:version`` line.
    mass : float
        ``:units mass``.
    length : float
        ``:units length``: ASF length units per inch (see ``length_unit_m``).
    angle_unit : str
        ``:units angle`` as given, ``"deg"`` or ``"rad"``. The angles stored
        in this object are in degrees either way.
    root : Root
        The ``:root`` section.
    bones : tuple of Bone
        In bonedata (file) order.
    hierarchy : tuple of (parent, children) pairs
        The ``:hierarchy`` lines in file order, each parent once.
    source : str
        Where the skeleton came from.
    """

    name: str
    version: str
    mass: float
    length: float
    angle_unit: str
    root: Root
    bones: tuple[Bone, ...]
    hierarchy: tuple[tuple[str, tuple[str, ...]], ...]
    source: str = "<memory>"

    def __post_init__(self) -> None:
        names = [b.name for b in self.bones]
        if len(set(names)) != len(names) or "root" in names:
            raise SpecError(f"{self.source}: bone names must be unique and not 'root': {names}")
        known = {"root", *names}
        parents = self.parents
        for parent, children in self.hierarchy:
            unknown = [n for n in (parent, *children) if n not in known]
            if unknown:
                raise SpecError(f"{self.source}: hierarchy names unknown bones {unknown}")
        orphans = [n for n in names if n not in parents]
        if orphans:
            raise SpecError(f"{self.source}: bones without a parent in the hierarchy: {orphans}")

    @property
    def length_unit_m(self) -> float:
        """Metres per ASF length unit: ``0.0254 / length``."""
        return 0.0254 / self.length

    @property
    def channels(self) -> tuple[str, ...]:
        """Root channels in ``order`` order, then each bone's dofs in bonedata order."""
        names = [f"root.{d}" for d in self.root.order]
        for bone in self.bones:
            names.extend(f"{bone.name}.{d}" for d in bone.dofs)
        return tuple(names)

    @property
    def rotation_orders(self) -> dict[str, str]:
        """Joint -> extrinsic rotation order, for the root and each bone with rotation dofs.

        The root's order is ``axis`` restricted to the rotation channels it
        has; a bone's is its rotation dofs in dof order.
        """
        rot = {d[1] for d in self.root.order if d in ROTATION_AXES}
        orders = {"root": "".join(a for a in self.root.axis_order if a in rot)} if rot else {}
        for bone in self.bones:
            if bone.rotation_order:
                orders[bone.name] = bone.rotation_order
        return orders

    @property
    def parents(self) -> dict[str, str]:
        """Bone -> parent name (the root has no entry)."""
        return {child: parent for parent, children in self.hierarchy for child in children}

    @property
    def children(self) -> dict[str, tuple[str, ...]]:
        """Name -> children in hierarchy order (leaves map to ``()``)."""
        out: dict[str, tuple[str, ...]] = {"root": ()}
        out.update({b.name: () for b in self.bones})
        out.update(dict(self.hierarchy))
        return out

    def bone(self, name: str) -> Bone:
        """The bone called ``name``.

        Raises
        ------
        SpecError
            If there is no such bone.
        """
        for bone in self.bones:
            if bone.name == name:
                return bone
        raise SpecError(
            f"{self.source}: no bone {name!r}; bones are {[b.name for b in self.bones]}"
        )


# --------------------------------------------------------------------------- ASF


_Item = tuple[int, list[str]]  # (1-based line number, tokens without comment)


def _to_degrees(bone: Bone) -> Bone:
    """``bone`` with its axis and rotation limits converted from radians to degrees."""
    return dataclasses.replace(
        bone,
        axis=_vec3_degrees(bone.axis),
        limits=tuple(
            (math.degrees(lo), math.degrees(hi)) if d in ROTATION_AXES else (lo, hi)
            for d, (lo, hi) in zip(bone.dofs, bone.limits, strict=True)
        ),
    )


def _vec3_degrees(v: Vec3) -> Vec3:
    return (math.degrees(v[0]), math.degrees(v[1]), math.degrees(v[2]))


class _AsfParser:
    """Reads an ASF file from its comment-free, non-blank lines."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.items: list[_Item] = []
        for n, raw in enumerate(read_lines(path), 1):
            tokens = strip_comment(raw).split()
            if tokens:
                self.items.append((n, tokens))

    def error(self, line: int | None, message: str) -> MocapFormatError:
        return MocapFormatError(self.path, line, message)

    def section_end(self, i: int) -> int:
        """Index of the next ``:keyword`` item at or after ``i``."""
        while i < len(self.items) and not self.items[i][1][0].startswith(":"):
            i += 1
        return i

    def floats(self, line: int, tokens: list[str], n: int, what: str) -> list[float]:
        if len(tokens) != n:
            raise self.error(line, f"{what} needs {n} number(s), got {len(tokens)}: {tokens}")
        values: list[float] = parse_floats(self.path, line, tokens, what)
        return values

    def vec3(self, line: int, tokens: list[str], what: str) -> Vec3:
        x, y, z = self.floats(line, tokens, 3, what)
        return (x, y, z)

    def axis_order(self, line: int, token: str, what: str) -> str:
        order = token.lower()
        if sorted(order) != ["x", "y", "z"]:
            raise self.error(line, f"{what} needs an order of X, Y, Z such as XYZ, got {token!r}")
        return order

    def parse(self) -> Skeleton:
        units = {"mass": 1.0, "length": 1.0}
        angle_unit = "deg"
        name = version = ""
        root: Root | None = None
        bones: list[Bone] | None = None
        links: tuple[tuple[str, tuple[str, ...]], ...] | None = None
        hierarchy_line = 0
        i = 0
        while i < len(self.items):
            line, tokens = self.items[i]
            key = tokens[0]
            if not key.startswith(":"):
                raise self.error(
                    line, f"expected a section keyword such as :units or :bonedata, got {key!r}"
                )
            end = self.section_end(i + 1)
            body = self.items[i + 1 : end]
            kw = key[1:].lower()
            if kw == "version":
                version = " ".join(tokens[1:])
            elif kw == "name":
                name = " ".join(tokens[1:])
            elif kw == "units":
                angle_unit = self.parse_units(body, units)
            elif kw == "root":
                root = self.parse_root(line, body)
            elif kw == "bonedata":
                bones = self.parse_bonedata(body)
            elif kw == "hierarchy":
                hierarchy_line = line
                links = self.parse_hierarchy(line, body)
            # :documentation and sections unknown to Acclaim 1.10 carry nothing we use.
            i = end
        for section, value in (("root", root), ("bonedata", bones), ("hierarchy", links)):
            if value is None:
                raise self.error(
                    None, f"no :{section} section; an ASF needs :root, :bonedata and :hierarchy"
                )
        assert root is not None
        assert bones is not None
        assert links is not None
        links = self.check_hierarchy(links, hierarchy_line, bones)
        if angle_unit == "rad":
            root = dataclasses.replace(root, orientation=_vec3_degrees(root.orientation))
            bones = [_to_degrees(b) for b in bones]
        return Skeleton(
            name=name,
            version=version,
            mass=units["mass"],
            length=units["length"],
            angle_unit=angle_unit,
            root=root,
            bones=tuple(bones),
            hierarchy=links,
            source=str(self.path),
        )

    def parse_units(self, body: list[_Item], units: dict[str, float]) -> str:
        """Fill ``units`` (mass, length) from the section; return the angle unit."""
        angle_unit = "deg"
        for n, toks in body:
            if len(toks) != 2:
                raise self.error(n, f"expected 'mass|length|angle VALUE' in :units, got {toks}")
            unit = toks[0].lower()
            if unit == "angle":
                if toks[1].lower() not in _ANGLE_UNITS:
                    raise self.error(n, f"angle unit must be deg or rad, got {toks[1]!r}")
                angle_unit = _ANGLE_UNITS[toks[1].lower()]
            elif unit in units:
                value = parse_float(self.path, n, toks[1], f"units {unit}")
                if not value > 0:
                    raise self.error(n, f"units {unit} must be positive, got {value}")
                units[unit] = value
            else:
                raise self.error(n, f"expected a unit mass, length or angle, got {toks[0]!r}")
        return angle_unit

    def parse_root(self, line: int, body: list[_Item]) -> Root:
        order: tuple[str, ...] | None = None
        axis = "xyz"
        position = orientation = (0.0, 0.0, 0.0)
        for n, toks in body:
            key, args = toks[0].lower(), toks[1:]
            if key == "order":
                order = tuple(a.lower() for a in args)
                bad = [a for a in order if a not in _ROOT_DOFS]
                if bad or len(set(order)) != len(order) or not order:
                    raise self.error(
                        n, f"root order needs distinct channels among TX TY TZ RX RY RZ, got {args}"
                    )
            elif key == "axis":
                if len(args) != 1:
                    raise self.error(n, f"root axis needs one order such as XYZ, got {args}")
                axis = self.axis_order(n, args[0], "root axis")
            elif key == "position":
                position = self.vec3(n, args, "root position")
            elif key == "orientation":
                orientation = self.vec3(n, args, "root orientation")
            else:
                raise self.error(
                    n, f"expected order, axis, position or orientation in :root, got {toks[0]!r}"
                )
        if order is None:
            raise self.error(
                line, "the :root section has no 'order' line (e.g. order TX TY TZ RX RY RZ)"
            )
        return Root(order=order, axis_order=axis, position=position, orientation=orientation)

    def parse_bonedata(self, body: list[_Item]) -> list[Bone]:
        bones: list[Bone] = []
        first_line: dict[str, int] = {}
        i = 0
        while i < len(body):
            line, toks = body[i]
            if toks[0].lower() != "begin":
                raise self.error(line, f"expected 'begin' to open a bone block, got {toks[0]!r}")
            j = i + 1
            while j < len(body) and body[j][1][0].lower() != "end":
                if body[j][1][0].lower() == "begin":
                    raise self.error(
                        body[j][0], f"expected 'end' to close the bone begun at line {line}"
                    )
                j += 1
            if j == len(body):
                raise self.error(
                    line, "bone block has no 'end'; expected 'end' before the next section"
                )
            bone = self.parse_bone(line, body[i + 1 : j])
            if bone.name in first_line or bone.name == "root":
                why = (
                    "'root' names the root"
                    if bone.name == "root"
                    else f"first at line {first_line[bone.name]}"
                )
                raise self.error(line, f"bone name {bone.name!r} is used twice ({why})")
            first_line[bone.name] = line
            bones.append(bone)
            i = j + 1
        return bones

    def parse_bone(self, begin: int, body: list[_Item]) -> Bone:
        bone_id: int | None = None
        name: str | None = None
        direction: Vec3 | None = None
        length: float | None = None
        axis: Vec3 | None = None
        axis_order = "xyz"
        dofs: tuple[str, ...] = ()
        limits: tuple[tuple[float, float], ...] = ()
        limits_line = begin
        k = 0
        while k < len(body):
            n, toks = body[k]
            key, args = toks[0].lower(), toks[1:]
            k += 1
            if key == "id":
                if len(args) != 1 or not args[0].lstrip("-").isdigit():
                    raise self.error(n, f"bone id must be one integer, got {args}")
                bone_id = int(args[0])
            elif key == "name":
                if len(args) != 1:
                    raise self.error(n, f"bone name must be one word, got {args}")
                name = args[0]
            elif key == "direction":
                direction = self.vec3(n, args, "bone direction")
            elif key == "length":
                length = self.floats(n, args, 1, "bone length")[0]
            elif key == "axis":
                if len(args) != 4:
                    raise self.error(
                        n, f"bone axis needs 3 angles and an order (0 0 20 XYZ), got {args}"
                    )
                axis = self.vec3(n, args[:3], "bone axis")
                axis_order = self.axis_order(n, args[3], "bone axis")
            elif key == "dof":
                dofs = tuple(a.lower() for a in args)
                if not dofs or len(set(dofs)) != len(dofs) or not set(dofs) <= set(BONE_DOFS):
                    raise self.error(
                        n, f"dof needs distinct names among {' '.join(BONE_DOFS)}, got {args}"
                    )
            elif key == "limits":
                # The pairs may span lines; continuation lines start with '('.
                text = [" ".join(args)]
                while k < len(body) and body[k][1][0].startswith("("):
                    text.append(" ".join(body[k][1]))
                    k += 1
                joined = " ".join(text)
                pairs = _LIMIT_PAIR.findall(joined)
                if _LIMIT_PAIR.sub("", joined).strip() or not pairs:
                    raise self.error(n, f"limits need '(lo hi)' pairs, one per dof, got {joined!r}")
                limits = tuple(
                    (parse_float(self.path, n, lo, "limit"), parse_float(self.path, n, hi, "limit"))
                    for lo, hi in pairs
                )
                limits_line = n
            elif key in ("bodymass", "cofmass"):
                pass  # Acclaim extras that play no part in the motion channels.
            else:
                raise self.error(
                    n,
                    "expected id, name, direction, length, axis, dof or limits in a bone block, "
                    f"got {toks[0]!r}",
                )
        if name is None or direction is None or length is None or axis is None:
            missing = [
                f
                for f, v in (
                    ("name", name),
                    ("direction", direction),
                    ("length", length),
                    ("axis", axis),
                )
                if v is None
            ]
            raise self.error(begin, f"bone block lacks {', '.join(missing)}")
        if limits and len(limits) != len(dofs):
            raise self.error(
                limits_line,
                f"bone {name!r} has {len(dofs)} dof(s) ({' '.join(dofs) or 'none'}) "
                f"but {len(limits)} limit pair(s); expected one (lo hi) pair per dof",
            )
        return Bone(
            name=name,
            id=bone_id,
            direction=direction,
            length=length,
            axis=axis,
            axis_order=axis_order,
            dofs=dofs,
            limits=limits,
        )

    def parse_hierarchy(
        self, line: int, body: list[_Item]
    ) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """The ``parent child ...`` lines, as given (checked by :meth:`check_hierarchy`)."""
        if not body or body[0][1][0].lower() != "begin":
            got = " ".join(body[0][1]) if body else "the next section"
            raise self.error(
                body[0][0] if body else line, f"expected 'begin' after :hierarchy, got {got!r}"
            )
        self.link_lines: list[int] = []
        links: list[tuple[str, tuple[str, ...]]] = []
        for n, toks in body[1:]:
            if toks[0].lower() == "end":
                return tuple(links)
            if len(toks) < 2:
                raise self.error(n, f"expected 'parent child [child ...]', got {toks}")
            links.append((toks[0], tuple(toks[1:])))
            self.link_lines.append(n)
        raise self.error(line, "the :hierarchy section has no 'end'")

    def check_hierarchy(
        self, links: tuple[tuple[str, tuple[str, ...]], ...], line: int, bones: list[Bone]
    ) -> tuple[tuple[str, tuple[str, ...]], ...]:
        """Links merged per parent; every bone must hang off the root exactly once."""
        known = {"root"} | {b.name for b in bones}
        children: dict[str, list[str]] = {}
        parent_of: dict[str, tuple[str, int]] = {}
        for n, (parent, kids) in zip(self.link_lines, links, strict=True):
            for name in (parent, *kids):
                if name not in known:
                    raise self.error(
                        n, f"hierarchy names {name!r}, which is not 'root' or a bone of :bonedata"
                    )
            for kid in kids:
                if kid == "root":
                    raise self.error(n, "'root' cannot be a child in the hierarchy")
                if kid in parent_of:
                    first, at = parent_of[kid]
                    raise self.error(
                        n,
                        f"bone {kid!r} gets a second parent {parent!r} "
                        f"(its parent is {first!r}, line {at})",
                    )
                parent_of[kid] = (parent, n)
            children.setdefault(parent, []).extend(kids)
        reached, todo = {"root"}, ["root"]
        while todo:
            for kid in children.get(todo.pop(), []):
                if kid not in reached:
                    reached.add(kid)
                    todo.append(kid)
        stray = [b.name for b in bones if b.name not in reached]
        if stray:
            raise self.error(
                line,
                f"bones not connected to the root through :hierarchy: {stray}; "
                "each bone needs a parent",
            )
        return tuple((p, tuple(k)) for p, k in children.items())


def read_asf(path: str | Path) -> Skeleton:
    """Read an Acclaim ASF skeleton.

    Parameters
    ----------
    path : str or Path
        The ``.asf`` file.

    Returns
    -------
    Skeleton
        Bones in bonedata order, with limits and hierarchy; angles in degrees.

    Raises
    ------
    MocapFormatError
        With the offending line, if the file does not follow the format.
    """
    return _AsfParser(Path(path)).parse()


# --------------------------------------------------------------------------- AMC


@dataclass(frozen=True)
class _Layout:
    """Where each AMC line's values go in a frame row."""

    start: dict[str, int]  # bone -> first column
    count: dict[str, int]  # bone -> number of values (0 for dof-less bones)
    required: frozenset[str]  # bones every frame must list
    n_columns: int
    rotation_columns: NDArray[np.intp]


def _layout(skeleton: Skeleton) -> _Layout:
    start: dict[str, int] = {"root": 0}
    count: dict[str, int] = {"root": len(skeleton.root.order)}
    col = count["root"]
    for bone in skeleton.bones:
        start[bone.name], count[bone.name] = col, len(bone.dofs)
        col += len(bone.dofs)
    rot = [i for i, c in enumerate(skeleton.channels) if c.rpartition(".")[2] in ROTATION_AXES]
    return _Layout(
        start=start,
        count=count,
        required=frozenset(n for n, c in count.items() if c > 0),
        n_columns=col,
        rotation_columns=np.array(rot, dtype=np.intp),
    )


def _is_frame_number(text: str) -> bool:
    return text.isascii() and text.isdigit()


def _read_header(path: Path, lines: list[str]) -> tuple[int, str | None]:
    """Index of the first frame-number line, and the AMC's angle unit if it states one."""
    unit: tuple[str, int] | None = None
    for i, raw in enumerate(lines):
        tokens = strip_comment(raw).split()
        if not tokens:
            continue
        key = tokens[0]
        if key.startswith(":"):
            kw = key[1:].upper()
            if kw in ("DEGREES", "RADIANS"):
                new = "deg" if kw == "DEGREES" else "rad"
                if unit is not None and unit[0] != new:
                    raise MocapFormatError(
                        path, i + 1, f"{key} contradicts the angle keyword at line {unit[1]}"
                    )
                unit = (new, i + 1)
            # :FULLY-SPECIFIED and other keywords do not change how values are read.
            continue
        if len(tokens) == 1 and _is_frame_number(key):
            return i, unit[0] if unit else None
        raise MocapFormatError(
            path,
            i + 1,
            f"expected a frame number (e.g. 1) to start the first frame, got {raw.strip()!r}",
        )
    raise MocapFormatError(path, None, "no frames: expected a frame number line after the header")


def _read_fast(lines: list[str], first: int, layout: _Layout) -> NDArray[np.float64] | None:
    """Frames of a file whose frames all list the same bones in the same order, else None.

    Tokenises the whole body at once, with a sentinel token at each line end
    so the line structure is checked as well; anything unexpected returns
    None and leaves the file to the exact line-by-line reader.
    """
    body = lines[first:]
    while body and not body[-1].strip():
        body.pop()
    stride = 1
    while stride < len(body) and not _is_frame_number(body[stride].strip()):
        stride += 1
    order = [line.split(None, 1)[0] if line.strip() else "" for line in body[1:stride]]
    if len(set(order)) != len(order) or set(order) != layout.required or len(body) % stride:
        return None
    n_frames = len(body) // stride
    joined = " \x00 ".join(body) + " \x00"
    if "#" in joined:
        return None
    tokens = joined.split()
    per_frame = 2 + sum(2 + layout.count[b] for b in order)
    if len(tokens) != n_frames * per_frame:
        return None
    first_number = int(body[0])
    if tokens[0::per_frame] != [str(k) for k in range(first_number, first_number + n_frames)]:
        return None
    ends = ["\x00"] * n_frames
    if tokens[1::per_frame] != ends:
        return None
    out = np.empty((n_frames, layout.n_columns), dtype=np.float64)
    pos = 2
    for bone in order:
        if tokens[pos::per_frame] != [bone] * n_frames:
            return None
        col = layout.start[bone]
        for k in range(layout.count[bone]):
            try:
                out[:, col + k] = list(map(float, tokens[pos + 1 + k :: per_frame]))
            except ValueError:
                return None
        pos += 1 + layout.count[bone]
        if tokens[pos::per_frame] != ends:
            return None
        pos += 1
    return out


def _read_general(path: Path, lines: list[str], first: int, layout: _Layout) -> NDArray[np.float64]:
    """Frames of any valid file, bones in any order, comments anywhere; precise errors."""
    rows: list[list[float]] = []
    row: list[float] = []
    seen: dict[str, int] = {}
    frame_line = 0
    frame_number = -1

    def close_frame(next_line: int | None) -> None:
        missing = layout.required - seen.keys()
        if missing:
            where = f"before line {next_line}" if next_line else "before the end of the file"
            listed = ", ".join(sorted(missing))
            raise MocapFormatError(
                path,
                frame_line,
                f"frame {frame_number} is truncated: missing bone(s) {listed} ({where}); "
                f"each frame needs a line for each of the {len(layout.required)} bones with values",
            )
        rows.append(row)

    for i in range(first, len(lines)):
        line_no = i + 1
        tokens = strip_comment(lines[i]).split()
        if not tokens:
            continue
        head = tokens[0]
        if _is_frame_number(head):
            if len(tokens) != 1:
                raise MocapFormatError(
                    path,
                    line_no,
                    f"expected a frame number alone on its line, got {lines[i].strip()!r}",
                )
            number = int(head)
            if frame_number >= 0:
                close_frame(line_no)
                if number != frame_number + 1:
                    raise MocapFormatError(
                        path,
                        line_no,
                        f"frame number out of sequence: expected {frame_number + 1} after frame "
                        f"{frame_number}, got {number}",
                    )
            frame_number, frame_line = number, line_no
            row = [math.nan] * layout.n_columns
            seen = {}
            continue
        if head.startswith(":"):
            raise MocapFormatError(
                path,
                line_no,
                f"header keyword {head} after frame data; keywords belong before frame 1",
            )
        if head not in layout.count:
            shown = ", ".join(list(layout.count)[:8])
            raise MocapFormatError(
                path,
                line_no,
                f"unknown bone {head!r}: expected a bone of the skeleton ({shown}, ...) "
                "or a frame number; is this AMC meant for another ASF?",
            )
        if head in seen:
            raise MocapFormatError(
                path,
                line_no,
                f"bone {head!r} appears twice in frame {frame_number} "
                f"(first at line {seen[head]}); each bone appears once per frame",
            )
        n = layout.count[head]
        if len(tokens) - 1 != n:
            raise MocapFormatError(
                path,
                line_no,
                f"bone {head!r} takes {n} value(s), got {len(tokens) - 1}",
            )
        start = layout.start[head]
        row[start : start + n] = parse_floats(path, line_no, tokens[1:], f"bone {head!r} value")
        seen[head] = line_no
    close_frame(None)
    return np.array(rows, dtype=np.float64).reshape(len(rows), layout.n_columns)


def read_amc(path: str | Path, skeleton: Skeleton, frame_rate: float = 120.0) -> Motion:
    """Read an Acclaim AMC motion.

    Parameters
    ----------
    path : str or Path
        The ``.amc`` file.
    skeleton : Skeleton
        The skeleton the AMC was recorded with (see :func:`read_asf`).
    frame_rate : float
        Frames per second; AMC files do not record it (CMU: 120).

    Returns
    -------
    Motion
        ``frames`` (T, D) float array with ``channels = skeleton.channels``,
        angles in degrees, translations in ASF length units.

    Raises
    ------
    MocapFormatError
        With the offending line: a frame lacking bones (the line of its frame
        number), an unknown or repeated bone, a wrong value count, a value
        that is not a number, or a frame number out of sequence (frames must
        count up by one from the first).
    """
    path = Path(path)
    if not (math.isfinite(frame_rate) and frame_rate > 0):
        raise SpecError(
            f"frame_rate must be a positive number of frames per second, got {frame_rate}"
        )
    lines = read_lines(path)
    first, amc_unit = _read_header(path, lines)
    layout = _layout(skeleton)
    frames = _read_fast(lines, first, layout)
    if frames is None:
        frames = _read_general(path, lines, first, layout)
    unit = amc_unit or skeleton.angle_unit
    if unit == "rad" and layout.rotation_columns.size:
        frames[:, layout.rotation_columns] = np.degrees(frames[:, layout.rotation_columns])
    return Motion(
        frames=frames,
        channels=skeleton.channels,
        frame_rate=frame_rate,
        source=str(path),
        rotation_orders=skeleton.rotation_orders,
        length_unit_m=skeleton.length_unit_m,
        up_axis="y",
    )


def find_asf(amc_path: str | Path) -> Path:
    """The ASF that belongs to an AMC file.

    ``<dir>/<stem before the first '_'>.asf`` (``16/16_15.amc`` ->
    ``16/16.asf``) if it exists, else the only ``.asf`` in the AMC's folder.

    Raises
    ------
    MocapFormatError
        If neither rule finds exactly one file.
    """
    amc_path = Path(amc_path)
    folder = amc_path.parent
    stem = amc_path.stem.split("_", 1)[0]
    for suffix in (".asf", ".ASF"):
        candidate = folder / f"{stem}{suffix}"
        if candidate.is_file():
            return candidate
    found = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".asf" and p.is_file())
    if len(found) == 1:
        return found[0]
    listed = f" ({', '.join(p.name for p in found)})" if found else ""
    raise MocapFormatError(
        amc_path,
        None,
        f"cannot tell which skeleton this AMC uses: no {stem}.asf beside it and "
        f"{len(found)} .asf files in {folder}{listed}; pass the skeleton explicitly, e.g. "
        "load_amc(path, skeleton=read_asf('subject.asf')) or "
        "load_motion(path, skeleton='subject.asf')",
    )


def load_amc(
    path: str | Path,
    skeleton: Skeleton | str | Path | None = None,
    frame_rate: float = 120.0,
) -> Motion:
    """Read an AMC motion, finding its ASF when not given.

    Parameters
    ----------
    path : str or Path
        The ``.amc`` file.
    skeleton : Skeleton, path or None
        The skeleton, or its ``.asf`` file; None looks for it with :func:`find_asf`.
    frame_rate : float
        Frames per second (CMU: 120).

    Returns
    -------
    Motion
        As :func:`read_amc`.
    """
    if not isinstance(skeleton, Skeleton):
        skeleton = read_asf(skeleton if skeleton is not None else find_asf(path))
    return read_amc(path, skeleton, frame_rate)
