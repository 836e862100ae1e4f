"""One robot description, three views: yourdfpy (the URDF), MuJoCo (the compiled model), torch (kinematics, dynamics).

Mechanical system (Peters & Schaal 2007, sec. 3): ``M(q) q'' + h(q, q') = u`` with ``h = C(q, q') q' + g(q)``,
exactly MuJoCo's ``M qacc = qfrc_applied + qfrc_passive - qfrc_bias`` without contacts, limits or passive
(damping/friction) forces: the torch model returns ``M`` (= ``mj_fullM``) and ``h`` (= ``qfrc_bias``).
"""

from __future__ import annotations

import importlib.metadata
import os
import sys
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterable, Mapping
from pathlib import Path
from urllib.parse import unquote

import mujoco
import numpy as np
import torch
import yourdfpy

import pytorch_kinematics as pk

from mpskills.robots.dynamics import (
    LinkInertials,
    combine_inertials,
    composite_rigid_body,
    recursive_newton_euler,
    spatial_inertia,
)
from mpskills.robots.kinematics import (
    ChainConstants,
    SpatialVector,
    build_pk_chain,
    link_frames,
    matmul,
    matvec,
    motion_subspace,
    point_acceleration,
    point_jacobian,
    velocity_product_acceleration,
)

ROBOT_NAMES = ("planar3", "arm7")
"""Names accepted by :meth:`Robot.load` (files ``URDF_DIR / f"{name}.urdf"``)."""

_SOURCE_URDF_DIR = Path(__file__).resolve().parents[2] / "urdf"
"""``urdf/`` at the top of a source checkout (also what an editable install sees)."""

_INSTALLED_URDF_DIR = Path("share", "mpskills", "urdf")
"""Where a wheel puts ``urdf/`` under the install's data prefix (``[tool.setuptools.data-files]``)."""


def _recorded_urdf_dir() -> Path | None:
    """The installed ``share/mpskills/urdf`` as listed in the mpskills distribution's RECORD, or None.

    Covers installs whose data prefix is not ``sys.prefix`` (``pip install --user``, ``--prefix``).
    """
    try:
        files = importlib.metadata.distribution("mpskills").files or ()
    except importlib.metadata.PackageNotFoundError:
        return None
    marker = (*_INSTALLED_URDF_DIR.parts, f"{ROBOT_NAMES[0]}.urdf")
    for file in files:
        if file.parts[-len(marker):] == marker:
            return Path(file.locate()).resolve().parent
    return None


def _urdf_dir_candidates() -> Iterable[Path]:
    """Directories searched for the robot descriptions, in order (lazily: the last one costs a metadata lookup)."""
    yield _SOURCE_URDF_DIR
    yield Path(sys.prefix) / _INSTALLED_URDF_DIR
    yield _SOURCE_URDF_DIR.parent / _INSTALLED_URDF_DIR  # pip install --target DIR: DIR/mpskills, DIR/share
    recorded = _recorded_urdf_dir()
    if recorded is not None:
        yield recorded


def urdf_dir() -> Path:
    """The directory of the shipped robot descriptions (``planar3.urdf``, ``arm7.urdf``, ``tball.xml``).

    The first of: the repository's top-level ``urdf/`` next to the package (source checkout, editable
    install); ``sys.prefix / "share/mpskills/urdf"`` (a wheel installed into this environment); ``share/
    mpskills/urdf`` beside the package's directory (``pip install --target``); the same directory wherever
    the installed distribution's RECORD puts it (``pip install --user`` or ``--prefix``). A directory counts
    when it holds every ``f"{name}.urdf"`` of :data:`ROBOT_NAMES`. Raises FileNotFoundError naming every
    directory searched.
    """
    searched = []
    for candidate in _urdf_dir_candidates():
        if all((candidate / f"{name}.urdf").is_file() for name in ROBOT_NAMES):
            return candidate
        if str(candidate) not in searched:
            searched.append(str(candidate))
    raise FileNotFoundError(
        f"mpskills: the robot descriptions ({', '.join(f'{n}.urdf' for n in ROBOT_NAMES)}) were not found; "
        f"searched {searched}. Use a source checkout (its top-level urdf/) or reinstall mpskills from one "
        f"(pip install .), which puts them in <prefix>/{_INSTALLED_URDF_DIR.as_posix()}")


URDF_DIR = urdf_dir()
"""Directory of the shipped robot descriptions (:func:`urdf_dir`, resolved once at import)."""

_MOVABLE = ("revolute", "continuous", "prismatic")


_KINEMATICS = ("native", "pytorch_kinematics")

_MESH_FORMATS = (".stl", ".obj", ".msh")
"""Mesh file suffixes MuJoCo reads (case-insensitive); a mesh in another format (Collada ``.dae``, ``.ply``, ...) that
MuJoCo loads must be converted first."""


def _robot_from(cls: type, description: dict, mj_model: mujoco.MjModel) -> "Robot":
    """The robot of ``description`` with ``mj_model`` in place of its freshly compiled one (``Robot.__reduce__``)."""
    robot = cls.from_description(description)
    robot.mj_model = mj_model
    return robot


def _resolve(name_or_path: str | Path) -> Path:
    """Path of a shipped robot name or of a URDF file (any suffix, as ``Robot(path)`` takes: the parse checks the
    ``<robot>`` root); ValueError for a bare name that is not shipped, FileNotFoundError for a missing file."""
    if str(name_or_path) in ROBOT_NAMES:
        return URDF_DIR / f"{name_or_path}.urdf"
    path = Path(name_or_path)
    if path.is_file():
        return path
    if not path.suffix and len(path.parts) == 1:
        raise ValueError(f"name_or_path: expected one of {ROBOT_NAMES} or a path to a URDF file, got {name_or_path!r}")
    raise FileNotFoundError(f"name_or_path: URDF file {str(path)!r} does not exist")


def _checked_package_dirs(package_dirs: Mapping[str, str | os.PathLike] | None) -> dict[str, Path]:
    """`package_dirs` as ``{package name: absolute directory}``; ValueError for another type, FileNotFoundError for a
    directory that does not exist."""
    if package_dirs is None:
        return {}
    if not isinstance(package_dirs, Mapping) or not all(
            isinstance(name, str) and isinstance(directory, (str, os.PathLike))
            for name, directory in package_dirs.items()):
        raise ValueError(f"package_dirs: expected a mapping {{package name: directory}} (str -> str or Path), e.g. "
                         f"{{'franka_description': '/path/to/franka_description'}}, got {package_dirs!r}")
    checked = {}
    for name, directory in package_dirs.items():
        path = Path(directory).expanduser().resolve()
        if not path.is_dir():
            raise FileNotFoundError(f"package_dirs[{name!r}]: directory {str(directory)!r} does not exist")
        checked[name] = path
    return checked


def _ros_package_path() -> list[Path]:
    """The roots listed in the ``ROS_PACKAGE_PATH`` environment variable (``os.pathsep``-separated), in order."""
    return [Path(root).expanduser() for root in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if root]


def _find_package(name: str, package_dirs: dict[str, Path], urdf_dir: Path) -> tuple[Path, str] | None:
    """Directory of ROS package `name` and where it was found, or None.

    First ``package_dirs[name]``; then each ``ROS_PACKAGE_PATH`` root, then `urdf_dir` and its ancestors (the layout
    ``name/urdf/robot.urdf`` beside ``name/meshes/``): a directory counts when it is itself named `name` or holds a
    folder `name` (not searched deeper). The first match wins, as ROS takes a package to be one directory.
    """
    if name in package_dirs:
        return package_dirs[name], "package_dirs"
    for roots, source in ((_ros_package_path(), "ROS_PACKAGE_PATH"),
                          ([urdf_dir, *urdf_dir.parents], "the URDF's ancestor directories")):
        for root in roots:
            for candidate in (root, root / name):
                if candidate.name == name and candidate.is_dir():
                    return candidate.resolve(), source
    return None


def _resolve_meshes(spec: mujoco.MjSpec, urdf_path: Path, package_dirs: dict[str, Path]) -> dict[str, Path]:
    """Point every mesh MuJoCo loads at its file by absolute path; returns the directory of each package they name.

    The meshes of ``spec.meshes`` are those of the collision geoms (MuJoCo's URDF import drops the ``<visual>`` ones
    unless the ``<mujoco>`` block sets ``discardvisual="false"``). A file name ``package://PKG/rest`` is
    ``rest`` in PKG's directory (:func:`_find_package`), ``file:///abs/x.stl`` is ``/abs/x.stl`` (percent-escapes
    decoded), and any other is a path relative to the URDF's directory joined with the ``<mujoco>`` block's ``meshdir``,
    as MuJoCo takes it (which has already cut it to its base name if the block sets ``strippath="true"``). The URDF's
    directory is that of its resolved path, as :meth:`Robot.description` names it.
    ValueError naming the mesh, its links, what was searched and how to fix it, for a package not found, a file that
    does not exist, or a format MuJoCo does not read (:data:`_MESH_FORMATS`).
    """
    urdf_dir = urdf_path.resolve().parent
    links: dict[str, list[str]] = {}
    for body in spec.bodies:
        for geom in body.geoms:
            links.setdefault(geom.meshname, []).append(body.name)
    packages = {}
    for mesh in spec.meshes:
        where = f"urdf_path: {str(urdf_path)!r}: mesh {mesh.file!r} of link {', '.join(links.get(mesh.name, []))}"
        scheme, separator, rest = mesh.file.partition("://")
        if not separator:
            path = urdf_dir / spec.compiler.meshdir / mesh.file
            origin = ("an absolute path" if Path(mesh.file).is_absolute() else
                      f"relative to the URDF's directory{' and meshdir' if spec.compiler.meshdir else ''}")
        elif scheme == "file":
            path, origin = urdf_dir / unquote(rest), "a file:// URI"
        elif scheme == "package":
            name, _, inner = rest.partition("/")
            found = _find_package(name, package_dirs, urdf_dir)
            if found is None:
                roots = [str(root) for root in _ros_package_path()]
                raise ValueError(
                    f"{where}: ROS package {name!r} not found; searched package_dirs {sorted(package_dirs)}, "
                    f"ROS_PACKAGE_PATH {roots if roots else '(unset)'} and {str(urdf_dir)!r} with its ancestors for a "
                    f"folder {name!r}. Pass package_dirs={{{name!r}: '/path/to/{name}'}} to Robot.load, or add the "
                    f"directory holding {name}/ to ROS_PACKAGE_PATH")
            packages[name] = found[0]
            path, origin = found[0] / inner, f"package {name!r} at {str(found[0])!r}, from {found[1]}"
        else:
            raise ValueError(f"{where}: unsupported URI scheme {scheme + '://'!r}; expected package://PKG/..., "
                             f"file:///... or a path relative to the URDF")
        if not path.is_file():
            raise ValueError(f"{where} resolves to {str(path)!r} ({origin}), which does not exist. Fix the file name, "
                             f"or give the package's directory by package_dirs= or ROS_PACKAGE_PATH")
        if path.suffix.lower() not in _MESH_FORMATS:
            raise ValueError(f"{where} is a {path.suffix or 'suffix-less'} file; MuJoCo reads STL, OBJ and MSH meshes "
                             f"only. Convert it, e.g. trimesh.load({str(path)!r}, force='mesh').export("
                             f"{str(path.with_suffix('.stl'))!r}) (trimesh reads .dae with pycollada installed), and "
                             f"name the converted file in the URDF")
        mesh.file = str(path)
    return packages


def _parse_urdf(path: Path) -> yourdfpy.URDF:
    """The URDF at `path` parsed by yourdfpy; ValueError naming the file if it is empty, not XML or not a URDF.

    The file is checked as XML first, so a broken file is reported here and not deep inside yourdfpy,
    whose lenient fallback parser would otherwise turn it into an unrelated error later.
    """
    text = path.read_bytes()
    if not text.strip():
        raise ValueError(f"urdf_path: {str(path)!r} is empty; expected a URDF (an XML file with a <robot> root)")
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise ValueError(f"urdf_path: {str(path)!r} is not well-formed XML ({error})") from None
    if root.tag != "robot":
        raise ValueError(f"urdf_path: {str(path)!r} has root element <{root.tag}>; expected <robot>")
    links = {link.get("name") for link in root.findall("link")}
    for joint in root.findall("joint"):
        name = joint.get("name")
        if joint.get("type") is None:
            raise ValueError(f"urdf_path: {str(path)!r}: joint {name!r} has no type attribute")
        for end in ("parent", "child"):
            element = joint.find(end)
            link = None if element is None else element.get("link")
            if link not in links:
                raise ValueError(f"urdf_path: {str(path)!r}: joint {name!r} names {end} link {link!r}, which is "
                                 f"not a <link> of the file")
    try:
        return yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    except Exception as error:
        raise ValueError(f"urdf_path: {str(path)!r} is not a valid URDF ({type(error).__name__}: {error})") from None


def _leaf_link(urdf: yourdfpy.URDF) -> str:
    """The only link that is no joint's parent (the default end effector)."""
    parents = {joint.parent for joint in urdf.robot.joints}
    leaves = [link.name for link in urdf.robot.links if link.name not in parents]
    if len(leaves) != 1:
        raise ValueError(f"ee_link: the URDF has several leaf links {leaves}; pass ee_link= to choose one")
    return leaves[0]


class Robot:
    """A serial-chain robot arm loaded from a URDF with a ``<mujoco>`` extension, fixed to the world at its root link.

    Views of the same file:
      - ``urdf`` (yourdfpy): ``joint_names`` (the movable joints, base to tip), ``joint_limits [n_dofs, 2]``
        (lower, upper as the simulation enforces them: +-inf for a continuous joint and for one whose ``<limit>``
        does not give lower < upper, which MuJoCo leaves unlimited), ``velocity_limits``, ``effort_limits``
        ``[n_dofs]`` (inf where the URDF gives none), ``joint_damping`` ``[n_dofs]`` (0 where none), all exact float64 CPU
        tensors (``.to(q)`` before mixing them with ``q``); ``moving_links`` (child link of each movable
        joint), ``link_offsets`` (each chain link's moving link and fixed 4x4 offset);
      - ``mj_model`` (MuJoCo, compiled from the URDF by ``mujoco.MjSpec``, contacts between the two links of
        a joint excluded): the bare arm, no actuators (a URDF creates none), gravity ``-9.81 z``; joint
        torques enter as ``qfrc_applied`` or through actuators added in a task scene. Body ``ee_link`` is the
        end effector (kept by ``fusestatic="false"``). Mesh geometry (STL, OBJ, MSH) is found as ROS tools find
        it: ``package://PKG/...`` through `package_dirs`, ``ROS_PACKAGE_PATH`` or the URDF's ancestor directories
        (see :meth:`load`), ``file://`` URIs and paths relative to the URDF; ``package_dirs`` (attribute) holds the
        directory of each package the loaded meshes named. :meth:`mj_spec` is the ``MjSpec`` it is compiled from, the
        start of a task's scene;
      - torch: batched forward kinematics, Jacobians and a composite-rigid-body / recursive Newton-Euler
        model of the chain root -> ``ee_link`` (:mod:`mpskills.robots.kinematics`, :mod:`~.dynamics`), and the
        same chain as a pytorch-kinematics ``SerialChain`` (:meth:`pk_chain`, the tests' reference).

    ``kinematics`` picks who computes :meth:`jacobian` and :meth:`jacobian_and_dot_qdot`: ``"native"`` (the
    default: this package's batched chain, ~10x faster) or ``"pytorch_kinematics"`` (``chain.jacobian`` on the
    whole flattened batch, and ``J'`` by ``torch.func.jvp`` of it); both agree to ~1e-15 (tested).

    ``gravity`` (float64 ``[3]``, from ``mj_model.opt.gravity``) enters :meth:`bias_forces`; the inertial
    parameters are ``constants()[1]``, read from ``mj_model`` (as the ``<mujoco>`` block's compiler options left them).

    Every method takes ``q`` (and ``qd``) of shape ``[*batch, n_dofs]``, any leading shape, and returns
    tensors of q's dtype and device; all are differentiable with respect to ``q`` and ``qd``. Poses and
    Jacobians are in the base (root link) frame, which MuJoCo puts at the world origin.
    Example (batched kinematics and dynamics of the 7-DoF arm)::

        >>> import torch
        >>> robot = Robot.load("arm7")
        >>> q = torch.zeros(4, robot.n_dofs, dtype=torch.float64)
        >>> robot.jacobian(q).shape, robot.mass_matrix(q).shape
        (torch.Size([4, 6, 7]), torch.Size([4, 7, 7]))
    """

    def __init__(self, urdf_path: str | Path, ee_link: str | None = None, kinematics: str = "native",
                 package_dirs: Mapping[str, str | os.PathLike] | None = None):
        if kinematics not in _KINEMATICS:
            raise ValueError(f"kinematics: expected one of {_KINEMATICS}, got {kinematics!r}")
        self.kinematics = kinematics
        path = Path(urdf_path)
        if not path.is_file():
            raise FileNotFoundError(f"urdf_path: URDF file {str(path)!r} does not exist")
        self.urdf_path = path
        package_dirs = _checked_package_dirs(package_dirs)
        self.urdf = _parse_urdf(path)
        self.ee_link = _leaf_link(self.urdf) if ee_link is None else ee_link
        if self.ee_link not in self.urdf.link_map:
            raise ValueError(f"ee_link: expected one of the URDF's links {list(self.urdf.link_map)}, got {self.ee_link!r}")
        chain = self._chain_joints()
        joints = [joint for joint in chain if joint.type != "fixed"]
        self.joint_names: list[str] = [joint.name for joint in joints]
        self.n_dofs = len(self.joint_names)
        if self.n_dofs == 0:
            raise ValueError(f"urdf_path: {str(path)!r} has no movable joint ({', '.join(_MOVABLE)}) between "
                             f"{self.urdf.base_link!r} and ee_link {self.ee_link!r}; expected a serial arm")
        self._check_joints(joints)
        self.moving_links = [joint.child for joint in joints]
        self._chain_joints_all = chain
        self.mj_model, self.package_dirs = self._compile_mujoco(package_dirs)
        self._constants = (ChainConstants.from_joints(chain), self._link_inertials())
        self._constants_cache: dict[tuple[torch.dtype, torch.device], tuple[ChainConstants, LinkInertials]] = {}
        self._pk_chains: dict[tuple[torch.dtype, torch.device], pk.SerialChain] = {}
        self.link_offsets = self._link_offsets(chain)

        limits = [joint.limit for joint in joints]
        # the range MuJoCo enforces: it leaves a joint unlimited unless its URDF gives lower < upper (missing ones are 0)
        limited = self.mj_model.jnt_limited.astype(bool)[:, None]
        self.joint_limits = self._tensor(np.where(limited, self.mj_model.jnt_range, [-np.inf, np.inf]))
        self.effort_limits = self._tensor([np.inf if lim is None or lim.effort is None else lim.effort for lim in limits])
        self.velocity_limits = self._tensor([np.inf if lim is None or lim.velocity is None else lim.velocity
                                             for lim in limits])
        self.joint_damping = self._tensor([0.0 if j.dynamics is None or j.dynamics.damping is None
                                           else j.dynamics.damping for j in joints])
        self.gravity = torch.as_tensor(self.mj_model.opt.gravity.copy(), dtype=torch.float64)

    @classmethod
    def load(cls, name_or_path: str | Path, ee_link: str | None = None, kinematics: str = "native",
             package_dirs: Mapping[str, str | os.PathLike] | None = None) -> "Robot":
        """Load a shipped robot by name (``"planar3"``, ``"arm7"``) or any URDF by path.

        `ee_link` defaults to the URDF's only leaf link (``"ee_link"`` for the shipped robots).
        `package_dirs` (``{package name: directory}``, e.g. ``{"franka_description": "~/ws/src/franka_description"}``)
        locates the ROS packages that mesh file names ``package://PKG/meshes/x.stl`` refer to. A package is looked
        up in `package_dirs` first, then in each root of the ``ROS_PACKAGE_PATH`` environment variable (roots holding
        package folders, ``:``-separated), then in the URDF's directory and its ancestors (the usual ``PKG/urdf/``,
        ``PKG/meshes/`` layout); ``file://`` URIs and relative paths (to the URDF's directory) need none. Only the
        meshes MuJoCo loads are resolved: the collision geoms' (``<visual>`` geoms are dropped by MuJoCo's URDF import
        unless the ``<mujoco>`` block sets ``discardvisual="false"``); the torch models use no geometry.
        Raises ValueError for an unknown name, a non-serial chain, a file MuJoCo cannot compile (e.g. a moving link
        without mass, an ``<inertial>`` without ``<mass>`` or ``<inertia>``), a mesh whose package or file is not found
        or that is not STL, OBJ or MSH, and FileNotFoundError for a missing file or package directory.
        """
        return cls(_resolve(name_or_path), ee_link=ee_link, kinematics=kinematics, package_dirs=package_dirs)

    def description(self) -> dict:
        """What :meth:`from_description` rebuilds this robot from: ``{"urdf": ..., "ee_link": ..., "kinematics": ...}``,
        and ``"package_dirs"`` where the meshes name ROS packages.

        ``"urdf"`` is the shipped name (``"arm7"``) for a file of :data:`URDF_DIR` named in :data:`ROBOT_NAMES`, so
        that another checkout or install finds its own copy, else the URDF's absolute path. ``"package_dirs"``:
        ``{package name: absolute directory}`` of the packages the meshes were found in (however they were found), so
        that the rebuilt robot takes the same files whatever its process's ``ROS_PACKAGE_PATH``. Plain strings only.
        """
        path = self.urdf_path.resolve()
        shipped = path.parent == URDF_DIR.resolve() and path.stem in ROBOT_NAMES and path.suffix == ".urdf"
        description = {"urdf": path.stem if shipped else str(path), "ee_link": self.ee_link,
                       "kinematics": self.kinematics}
        if self.package_dirs:
            description["package_dirs"] = {name: str(directory) for name, directory in self.package_dirs.items()}
        return description

    @classmethod
    def from_description(cls, description: dict) -> "Robot":
        """The robot of a :meth:`description` (loaded afresh: URDF parsed, MuJoCo model compiled).

        Raises ValueError for a description without ``"urdf"`` or with other keys, and what :meth:`load` raises.
        """
        keys = {"urdf", "ee_link", "kinematics", "package_dirs"}
        if not isinstance(description, dict) or "urdf" not in description or set(description) - keys:
            raise ValueError(f"description: expected a dict with 'urdf' and optionally 'ee_link', 'kinematics', "
                             f"'package_dirs', got {description!r}")
        return cls.load(description["urdf"], ee_link=description.get("ee_link"),
                        kinematics=description.get("kinematics", "native"),
                        package_dirs=description.get("package_dirs"))

    def __reduce__(self):
        """Pickle (and deep-copy) as the :meth:`description` and ``mj_model``: the copy rebuilds its URDF parse and
        torch model from the file and takes the MuJoCo model as it is now, edits included (``dof_damping``,
        ``opt.timestep``, ...), so that worker processes simulate the model this process does.

        (The yourdfpy parse holds a trimesh scene graph whose cache keeps a ``dict_keys`` view, which cannot be
        pickled; ``mujoco.MjModel`` pickles itself.)
        """
        return _robot_from, (type(self), self.description(), self.mj_model)

    def __repr__(self) -> str:
        return f"Robot({self.urdf_path.name!r}, n_dofs={self.n_dofs}, ee_link={self.ee_link!r})"

    # ---------------------------------------------------------------- construction helpers
    @staticmethod
    def _tensor(values) -> torch.Tensor:
        return torch.as_tensor(np.asarray(values, dtype=np.float64))

    def _chain_joints(self) -> list:
        """Joints from the root link to ee_link, base to tip (fixed ones included)."""
        parent_joint = {joint.child: joint for joint in self.urdf.robot.joints}
        chain, link = [], self.ee_link
        while link in parent_joint:
            chain.insert(0, parent_joint[link])
            link = parent_joint[link].parent
        return chain

    def _link_offsets(self, chain: list) -> dict[str, tuple[int, np.ndarray]]:
        """For each link on the chain: (index of the moving link it is fixed to, -1 for the base; 4x4 offset)."""
        offsets, moving = {self.urdf.base_link: (-1, np.eye(4))}, -1
        for joint in chain:
            if joint.type == "fixed":
                owner, offset = offsets[joint.parent]
                offsets[joint.child] = (owner, offset @ (np.eye(4) if joint.origin is None else joint.origin))
            else:
                moving += 1
                offsets[joint.child] = (moving, np.eye(4))
        return offsets

    def _check_joints(self, joints: list) -> None:
        """Every movable joint lies on the chain to ee_link and is revolute, continuous or prismatic."""
        for joint in joints:
            if joint.type not in _MOVABLE:
                raise ValueError(f"urdf_path: {str(self.urdf_path)!r}: joint {joint.name!r} has type {joint.type!r}; "
                                 f"expected one of {sorted(_MOVABLE)}")
            if joint.type != "continuous" and joint.limit is None:
                raise ValueError(f"urdf_path: {str(self.urdf_path)!r}: {joint.type} joint {joint.name!r} has no "
                                 f"<limit>; URDF requires one (lower, upper, effort, velocity)")
        off_chain = sorted(set(self.urdf.actuated_joint_names) - set(self.joint_names))
        if off_chain:
            raise ValueError(f"ee_link: movable joints {off_chain} are not on the chain from "
                             f"{self.urdf.base_link!r} to {self.ee_link!r}; expected a serial chain")

    def mj_spec(self) -> mujoco.MjSpec:
        """A fresh ``mujoco.MjSpec`` of the URDF as this robot compiles it, to build a task's scene on
        (``spec.worldbody.add_body(...)``, then ``spec.compile()``): every mesh it loads pointed at its file (from
        ``package_dirs``), contacts between the two links of every joint excluded. ``MjSpec.from_file(urdf_path)``
        alone has neither: it cannot open ``package://`` meshes."""
        return self._spec(self.package_dirs)[0]

    def _spec(self, package_dirs: dict[str, Path]) -> tuple[mujoco.MjSpec, dict[str, Path]]:
        """The URDF's MjSpec, its meshes found by :func:`_resolve_meshes`, excluding contacts between the two links of
        every joint; and the directory of each package the meshes named.

        MuJoCo filters parent-child contacts only when the parent moves; a first link whose parent is welded to
        the world (the base) would otherwise collide with it at every configuration.
        """
        try:
            spec = mujoco.MjSpec.from_file(str(self.urdf_path))
        except ValueError as error:
            raise ValueError(f"urdf_path: MuJoCo cannot compile {str(self.urdf_path)!r} ({error})") from None
        packages = _resolve_meshes(spec, self.urdf_path, package_dirs)
        for joint in self.urdf.robot.joints:
            exclude = spec.add_exclude()
            exclude.bodyname1, exclude.bodyname2 = joint.parent, joint.child
        return spec, packages

    def _compile_mujoco(self, package_dirs: dict[str, Path]) -> tuple[mujoco.MjModel, dict[str, Path]]:
        """The URDF's :meth:`_spec` compiled, checked to keep ``ee_link`` and the chain's joints; and the directory of
        each package the meshes named."""
        spec, packages = self._spec(package_dirs)
        try:
            model = spec.compile()
        except ValueError as error:
            raise ValueError(f"urdf_path: MuJoCo cannot compile {str(self.urdf_path)!r} ({error})") from None
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.ee_link) < 0:
            raise ValueError(f"urdf_path: {str(self.urdf_path)!r}: MuJoCo fused the fixed link {self.ee_link!r} away; "
                             'add <mujoco><compiler fusestatic="false"/></mujoco> to the URDF')
        mj_joints = [model.joint(i).name for i in range(model.njnt)]
        if mj_joints != self.joint_names:
            raise ValueError(f"urdf_path: {str(self.urdf_path)!r}: MuJoCo's joints {mj_joints} differ from the chain's "
                             f"{self.joint_names}")
        return model, packages

    def _link_inertials(self) -> LinkInertials:
        """Inertials of the moving links in their joint (body) frames as MuJoCo simulates them, fixed descendants merged.

        Read from the compiled model, not the URDF's ``<inertial>`` elements: the ``<mujoco>`` block's compiler options
        (``balanceinertia``, ``boundmass``/``boundinertia``, ``inertiafromgeom``) may change them, and ``M``, ``h`` are
        MuJoCo's. A body welded to a moving link joins it by the parallel-axis theorem; one welded to the base is left out.
        """
        model, data = self.mj_model, mujoco.MjData(self.mj_model)
        mujoco.mj_kinematics(model, data)  # at qpos0: the welds' relative poses do not depend on q
        moving = {model.body(name).id: i for i, name in enumerate(self.moving_links)}
        bodies: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[] for _ in moving]
        for body in range(1, model.nbody):
            owner = body
            while owner and owner not in moving:
                owner = int(model.body_parentid[owner])
            if not owner or model.body_mass[body] == 0.0:  # welded to the base, or massless
                continue
            frame = data.xmat[owner].reshape(3, 3).T  # base -> owner's body frame
            rot = frame @ data.ximat[body].reshape(3, 3)  # principal axes of the body's inertia in the owner's frame
            bodies[moving[owner]].append((model.body_mass[body], frame @ (data.xipos[body] - data.xpos[owner]),
                                          rot @ np.diag(model.body_inertia[body]) @ rot.T))
        merged = [combine_inertials(*(np.stack(x) for x in zip(*parts))) for parts in bodies]  # MuJoCo: every one has mass
        return LinkInertials(*(torch.as_tensor(np.stack(x), dtype=torch.float64) for x in zip(*merged)))

    # ---------------------------------------------------------------- input handling
    def _flat(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """`x` ``[*batch, n_dofs]`` as ``[B, n_dofs]``, checked."""
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point torch.Tensor of shape [*batch, {self.n_dofs}], "
                             f"got {type(x).__name__}{'' if not isinstance(x, torch.Tensor) else ' ' + str(x.dtype)}")
        if x.ndim == 0 or x.shape[-1] != self.n_dofs:
            raise ValueError(f"{name}: expected shape [*batch, {self.n_dofs}] (n_dofs={self.n_dofs} of "
                             f"{self.urdf_path.name}), got {tuple(x.shape)}")
        return x.reshape(-1, self.n_dofs)

    def _flat_pair(self, q: torch.Tensor, qd: torch.Tensor, name: str = "qd") -> tuple[torch.Tensor, torch.Tensor]:
        q_flat, qd_flat = self._flat(q, "q"), self._flat(qd, name)
        if qd.shape != q.shape or qd.dtype != q.dtype or qd.device != q.device:
            raise ValueError(f"{name}: expected the shape, dtype and device of q {tuple(q.shape)} {q.dtype} "
                             f"{q.device}, got {tuple(qd.shape)} {qd.dtype} {qd.device}")
        return q_flat, qd_flat

    # ---------------------------------------------------------------- kinematics
    def constants(self, dtype: torch.dtype = torch.float64,
                  device: torch.device | str = "cpu") -> tuple[ChainConstants, LinkInertials]:
        """Chain geometry and link inertials (fixed links merged) in `dtype` on `device` (cached)."""
        key = (dtype, torch.device(device))
        if key not in self._constants_cache:
            self._constants_cache[key] = tuple(c.to(dtype, torch.device(device)) for c in self._constants)
        return self._constants_cache[key]

    def pk_chain(self, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> pk.SerialChain:
        """The same chain as a pytorch-kinematics ``SerialChain`` (built from the yourdfpy parse; cached)."""
        key = (dtype, torch.device(device))
        if key not in self._pk_chains:
            self._pk_chains[key] = build_pk_chain(self.urdf.base_link, self._chain_joints_all).to(
                dtype=dtype, device=device)
        return self._pk_chains[key]

    def _frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, SpatialVector]:
        """Moving-link rotations ``[n, 3, 3, B]``, positions ``[n, 3, B]`` and motion subspaces ``[n, 3, B]`` x 2."""
        chain = self.constants(q.dtype, q.device)[0]
        rot, pos = link_frames(chain, q)
        return rot, pos, motion_subspace(chain, rot, pos)

    def _pose(self, rot: torch.Tensor, pos: torch.Tensor, link: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose ``([3, 3, B], [3, B])`` of a link on the chain from the moving-link frames (batch last)."""
        owner, offset = self.link_offsets[link]
        offset = torch.as_tensor(offset, dtype=pos.dtype, device=pos.device).unsqueeze(-1)
        if owner < 0:
            return offset[:3, :3].expand(3, 3, pos.shape[-1]), offset[:3, 3].expand(3, pos.shape[-1])
        return matmul(rot[owner], offset[:3, :3]), pos[owner] + matvec(rot[owner], offset[:3, 3])

    def forward_kinematics(self, q: torch.Tensor, link: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Pose of `link` (default ``ee_link``) in the base frame: position ``[*batch, 3]``, rotation ``[*batch, 3, 3]``."""
        link = self.ee_link if link is None else link
        if link not in self.link_offsets:
            raise ValueError(f"link: expected a link on the chain {list(self.link_offsets)}, got {link!r}")
        rot, pos, _ = self._frames(self._flat(q, "q"))
        rot, pos = self._pose(rot, pos, link)
        batch = q.shape[:-1]
        return pos.T.reshape(*batch, 3), rot.permute(2, 0, 1).reshape(*batch, 3, 3)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the ``ee_link`` origin, ``[x'; w] = J q'`` (linear rows first). ``[*batch, 6, n_dofs]``."""
        q_flat = self._flat(q, "q")
        if self.kinematics == "pytorch_kinematics":
            jac = self.pk_chain(q.dtype, q.device).jacobian(q_flat)
        else:
            rot, pos, motion = self._frames(q_flat)
            jac = point_jacobian(motion, self._pose(rot, pos, self.ee_link)[1])
        return jac.reshape(*q.shape[:-1], 6, self.n_dofs)

    def jacobian_and_dot_qdot(self, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``J(q)`` ``[*batch, 6, n_dofs]`` and ``J'(q, q') q'`` ``[*batch, 6]`` sharing one kinematics pass.

        ``[x''; w'] = J q'' + J' q'``: ``J' q'`` is the end-effector acceleration at ``q'' = 0`` (no gravity).
        """
        q_flat, qd_flat = self._flat_pair(q, qd)
        batch = q.shape[:-1]
        if self.kinematics == "pytorch_kinematics":
            jac, jac_dot = torch.func.jvp(self.pk_chain(q.dtype, q.device).jacobian, (q_flat,), (qd_flat,))
            return (jac.reshape(*batch, 6, self.n_dofs),
                    (jac_dot @ qd_flat.unsqueeze(-1)).reshape(*batch, 6))
        rot, pos, motion = self._frames(q_flat)
        point = self._pose(rot, pos, self.ee_link)[1]
        vel, acc = velocity_product_acceleration(motion, qd_flat)
        return (point_jacobian(motion, point).reshape(*batch, 6, self.n_dofs),
                point_acceleration(vel.map(lambda x: x[-1]), acc.map(lambda x: x[-1]), point).reshape(*batch, 6))

    def jacobian_dot_qdot(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``J'(q, q') q'``, the end-effector acceleration at ``q'' = 0`` (linear first). ``[*batch, 6]``."""
        return self.jacobian_and_dot_qdot(q, qd)[1]

    # ---------------------------------------------------------------- dynamics
    def _spatial(self, q: torch.Tensor):
        """Motion subspaces ``S`` and link spatial inertias about the base origin, link-first."""
        rot, pos, motion = self._frames(q)
        return motion, spatial_inertia(self.constants(q.dtype, q.device)[1], rot, pos)

    def _gravity(self, like: torch.Tensor) -> torch.Tensor:
        """Gravity ``g [3, 1]`` in the dtype/device of `like` (RNEA's base acceleration is ``[0; -g]``)."""
        return self.gravity.to(dtype=like.dtype, device=like.device).unsqueeze(-1)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space inertia ``M(q)`` (= MuJoCo ``mj_fullM``) by the composite-rigid-body algorithm. ``[*batch, n, n]``."""
        return composite_rigid_body(*self._spatial(self._flat(q, "q"))).reshape(*q.shape, self.n_dofs)

    def bias_forces(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """``h(q, q') = C(q, q') q' + g(q)`` (= MuJoCo ``qfrc_bias``) by recursive Newton-Euler. ``[*batch, n]``."""
        q_flat, qd_flat = self._flat_pair(q, qd)
        h = recursive_newton_euler(*self._spatial(q_flat), qd_flat, None, self._gravity(q))
        return h.reshape(q.shape)

    def mass_matrix_and_bias_forces(self, q: torch.Tensor, qd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M(q) [*batch, n, n], h(q, q') [*batch, n])`` sharing one kinematics pass."""
        q_flat, qd_flat = self._flat_pair(q, qd)
        motion, inertia = self._spatial(q_flat)
        h = recursive_newton_euler(motion, inertia, qd_flat, None, self._gravity(q))
        return composite_rigid_body(motion, inertia).reshape(*q.shape, self.n_dofs), h.reshape(q.shape)

    def inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Joint forces ``u = M(q) q'' + h(q, q')`` by recursive Newton-Euler. ``[*batch, n]``."""
        q_flat, qd_flat = self._flat_pair(q, qd)
        qdd_flat = self._flat_pair(q, qdd, "qdd")[1]
        u = recursive_newton_euler(*self._spatial(q_flat), qd_flat, qdd_flat, self._gravity(q))
        return u.reshape(q.shape)

    def forward_dynamics(self, q: torch.Tensor, qd: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint accelerations ``q'' = M(q)^-1 (u - h(q, q'))`` (Cholesky solve). ``[*batch, n]``.

        Row by row: a state whose ``M`` has no Cholesky factor (NaN/inf in ``q``, ``q'`` or ``u``) gives NaN
        accelerations in its own row only, as the other functions do.
        """
        self._flat_pair(q, u, "u")
        mass, bias = self.mass_matrix_and_bias_forces(q, qd)
        factor, info = torch.linalg.cholesky_ex(mass)
        qdd = torch.cholesky_solve((u - bias).unsqueeze(-1), factor).squeeze(-1)
        return torch.where((info == 0).unsqueeze(-1), qdd, torch.nan)
