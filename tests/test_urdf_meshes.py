"""URDF mesh geometry: package://, file:// and relative mesh file names found for MuJoCo's compile (Robot.load's
package_dirs, ROS_PACKAGE_PATH, the URDF's ancestors), the errors when they are not, and a mesh robot's model.

The robot is tests/data/arm7_custom.urdf with mesh collision geoms added (its inertials are all explicit, so the mesh
robot's dynamics are the primitive robot's); meshes are written by trimesh into a ROS-like layout under tmp_path.
"""

import copy
import pickle
import sys
from pathlib import Path
from urllib.parse import quote

import mujoco
import numpy as np
import pytest
import torch
import trimesh

from mpskills.control import ComputedTorqueController
from mpskills.policies import DMPPolicy, load_skill
from mpskills.primitives import DMP
from mpskills.robots import Robot
from mpskills.sim import make_env

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_custom_robot import URDF, _states, assert_model_matches_mujoco  # noqa: E402

PKG = "armpkg"
FILES = {"upper": "upper.stl", "fore": "fore arm.obj", "w3": "w3.stl"}  # in armpkg/meshes/
ORIGINS = {  # link: the collision geom's <origin> and <mesh> scale
    "upper": ('xyz="0.2 0 0" rpy="0.3 0.2 0.1"', "1 2 0.5"),
    "fore": ('xyz="0.15 0 0" rpy="0 1.5708 0"', None),
    "w3": ('xyz="0.02 0.01 0"', None),
}


def _box():
    """An off-centre box (8 vertices): its mesh frame is not its centre, which MuJoCo moves into the geom's pose."""
    return trimesh.creation.box([0.1, 0.06, 0.04]).apply_translation([0.03, 0.01, -0.005])


def _write_package(directory: Path, upper=None) -> Path:
    """The package folder ``directory/armpkg`` with the meshes FILES in armpkg/meshes/: upper (`upper`, default the
    box), fore (an OBJ cylinder) and w3 (an icosphere); returns it."""
    meshes = directory / PKG / "meshes"
    meshes.mkdir(parents=True)
    (_box() if upper is None else upper).export(meshes / FILES["upper"])
    trimesh.creation.cylinder(radius=0.03, height=0.3, sections=10).export(meshes / FILES["fore"])
    trimesh.creation.icosphere(subdivisions=1, radius=0.02).export(meshes / FILES["w3"])
    return directory / PKG


def _write_urdf(path: Path, collisions: dict[str, str], visual: str | None = None, mujoco_block: str = "") -> Path:
    """arm7_custom.urdf with a collision mesh of file name ``collisions[link]`` on each link (at ORIGINS[link]), a
    visual mesh `visual` on w2 and `mujoco_block` inside a <mujoco> element, written to `path`."""
    text = URDF.read_text()
    if mujoco_block:
        text = text.replace('<robot name="arm7_custom">', f'<robot name="arm7_custom"><mujoco>{mujoco_block}</mujoco>')
    for link, filename in collisions.items():
        origin, scale = ORIGINS[link]
        scale = "" if scale is None else f' scale="{scale}"'
        tag = f'<link name="{link}">'
        assert text.count(tag) == 1
        text = text.replace(tag, f'{tag}<collision><origin {origin}/><geometry><mesh filename="{filename}"{scale}/>'
                                 f'</geometry></collision>')
    if visual is not None:
        text = text.replace('<link name="w2">', f'<link name="w2"><visual><geometry><mesh filename="{visual}"/>'
                                                f'</geometry></visual>')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.fixture(autouse=True)
def _no_ros_package_path(monkeypatch):
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)


@pytest.fixture(scope="module")
def mesh_robot(tmp_path_factory):
    """The layout ws/src/armpkg/{urdf/arm.urdf, meshes/}: upper by package:// (found as the URDF's ancestor), fore by a
    file:// URI (its space escaped as %20), w3 by a relative path; a visual-only Collada mesh of a package that exists
    nowhere on w2."""
    package = _write_package(tmp_path_factory.mktemp("mesh") / "ws" / "src")
    collisions = {"upper": f"package://{PKG}/meshes/upper.stl",
                  "fore": f"file://{quote(str(package))}/meshes/fore%20arm.obj", "w3": "../meshes/w3.stl"}
    path = _write_urdf(package / "urdf" / "arm.urdf", collisions, visual="package://nowhere/meshes/w2.dae")
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("ROS_PACKAGE_PATH", raising=False)
        return Robot.load(path, ee_link="tcp")


def test_mesh_geoms_are_the_files_placed_where_the_urdf_says(mesh_robot):
    """MuJoCo's model holds the three collision meshes (the visual .dae is discarded, as MuJoCo's URDF import drops
    <visual> geoms), each with the vertex count trimesh reads from its file, and at 4 configurations its vertices in
    the world are the file's vertices, scaled, through the URDF's link pose (yourdfpy's FK) and <origin>: to 1e-6 m
    (MuJoCo stores mesh vertices in float32)."""
    model, urdf = mesh_robot.mj_model, mesh_robot.urdf
    package = mesh_robot.urdf_path.parents[1]
    assert mesh_robot.package_dirs == {PKG: package}
    geoms = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert model.nmesh == 3 and sorted(model.body(model.geom_bodyid[g]).name for g in geoms) == ["fore", "upper", "w3"]
    data = mujoco.MjData(model)
    for q in _states(mesh_robot, (4,), seed=11)[0]:
        data.qpos[:] = q.numpy()
        mujoco.mj_kinematics(model, data)
        urdf.update_cfg(dict(zip(mesh_robot.joint_names, q.tolist())))
        for g in geoms:
            link = model.body(model.geom_bodyid[g]).name
            collision = urdf.link_map[link].collisions[0]
            vertices = trimesh.load(package / "meshes" / FILES[link]).vertices
            pose = urdf.get_transform(link) @ collision.origin
            scale = np.ones(3) if collision.geometry.mesh.scale is None else collision.geometry.mesh.scale
            expected = (vertices * scale) @ pose[:3, :3].T + pose[:3, 3]
            mesh = model.geom_dataid[g]
            local = model.mesh_vert[model.mesh_vertadr[mesh]:][:model.mesh_vertnum[mesh]]
            assert len(local) == len(vertices), link
            world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
            distance = np.linalg.norm(world[:, None] - expected[None], axis=-1)
            assert max(distance.min(0).max(), distance.min(1).max()) <= 1e-6, link


def test_mesh_robot_model_matches_mujoco_and_its_primitive_twin(mesh_robot):
    """The mesh robot's model agrees with MuJoCo (the checks of the custom robot, pytorch-kinematics included), and
    with arm7_custom.urdf's (primitive geoms, same inertials): the same link inertials in MuJoCo, and FK, J, J' q', M, h
    (and J by kinematics="pytorch_kinematics") to 1e-12; MuJoCo then simulates it (1 s under gravity, contacts on: finite;
    no contact arises on this path)."""
    assert_model_matches_mujoco(mesh_robot)
    twin = Robot.load(URDF, ee_link="tcp")
    for name in ("body_mass", "body_inertia", "body_ipos", "body_iquat"):
        np.testing.assert_array_equal(getattr(mesh_robot.mj_model, name), getattr(twin.mj_model, name))
    q, qd = _states(twin, (16,), seed=12)

    def model(arm):
        return (*arm.forward_kinematics(q), *arm.jacobian_and_dot_qdot(q, qd), *arm.mass_matrix_and_bias_forces(q, qd))

    assert all((a - b).abs().max() <= 1e-12 for a, b in zip(model(mesh_robot), model(twin)))
    pk_robot = Robot.load(mesh_robot.urdf_path, ee_link="tcp", kinematics="pytorch_kinematics")
    assert (pk_robot.jacobian(q) - twin.jacobian(q)).abs().max() <= 1e-12
    data = mujoco.MjData(mesh_robot.mj_model)
    data.qpos[:] = q[0].numpy()
    mujoco.mj_step(mesh_robot.mj_model, data, nstep=round(1.0 / mesh_robot.mj_model.opt.timestep))
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()


def test_mj_spec_is_the_resolved_spec_a_task_scene_starts_from(mesh_robot):
    """robot.mj_spec() compiles to robot.mj_model (same mesh vertices, geom poses, contact exclusions) and takes added
    scene bodies, where MjSpec.from_file(urdf_path) cannot open the package:// mesh; make_env on a task whose scene is
    the robot's model (via_point) rolls out stable and finite (zero torques, 20 steps)."""
    with pytest.raises(ValueError, match="Error opening file 'package:/armpkg/meshes/upper.stl'"):
        mujoco.MjSpec.from_file(str(mesh_robot.urdf_path)).compile()
    model = mesh_robot.mj_spec().compile()
    for name in ("mesh_vert", "geom_pos", "geom_quat", "exclude_signature", "body_inertia"):
        np.testing.assert_array_equal(getattr(model, name), getattr(mesh_robot.mj_model, name))
    spec = mesh_robot.mj_spec()
    spec.worldbody.add_body(name="table", pos=[0.5, 0, 0]).add_geom(size=[0.2, 0.2, 0.01],
                                                                   type=mujoco.mjtGeom.mjGEOM_BOX)
    assert spec.compile().ngeom == mesh_robot.mj_model.ngeom + 1
    env = make_env("via_point", robot=mesh_robot, num_envs=2, horizon=20)
    episodes = env.rollout(20, policy=lambda td: td.set("action", torch.zeros(2, 7, dtype=torch.float64)))
    assert episodes["next", "q"].isfinite().all() and not episodes["next", "unstable"].any()


def test_task_scenes_start_from_the_resolved_spec(mesh_robot):
    """The T-ball and ball-in-a-cup scenes and a task's own scene (``BatchedMujocoEnv._robot_spec``) hold the mesh
    robot's meshes as it compiles them (they read the URDF with MjSpec.from_file before: the package:// mesh did not
    open)."""
    from mpskills.sim import build_ball_in_cup_model, build_tball_model

    env = make_env("via_point", robot=mesh_robot, num_envs=1, horizon=2)
    for model in (build_tball_model(mesh_robot), build_ball_in_cup_model(mesh_robot), env._robot_spec().compile()):
        assert model.nmesh == mesh_robot.mj_model.nmesh > 0
        np.testing.assert_array_equal(model.mesh_vert, mesh_robot.mj_model.mesh_vert)


UPPERS = {  # where a copy of the package is, and its upper mesh (told apart by vertex count)
    "package_dirs": (trimesh.creation.icosphere(subdivisions=0, radius=0.05), 12),
    "ROS_PACKAGE_PATH": (trimesh.creation.icosphere(subdivisions=2, radius=0.05), 162),
    "ancestor": (_box(), 8),
}


@pytest.mark.parametrize("routes", [["package_dirs"], ["ROS_PACKAGE_PATH"], ["ancestor"],
                                    ["package_dirs", "ROS_PACKAGE_PATH", "ancestor"], ["ROS_PACKAGE_PATH", "ancestor"],
                                    ["package_dirs", "ancestor"]])
def test_a_package_is_found_by_package_dirs_then_ros_package_path_then_the_urdfs_ancestors(tmp_path, monkeypatch,
                                                                                            routes):
    """package://armpkg/meshes/upper.stl with a copy of armpkg where each route finds one (package_dirs; the second root
    of ROS_PACKAGE_PATH, the first lacking it; the URDF in armpkg/urdf/): the first route in that order wins, as the
    compiled mesh's vertex count says."""
    packages = {route: _write_package(tmp_path / route, UPPERS[route][0]) for route in routes}
    urdf_dir = packages["ancestor"] / "urdf" if "ancestor" in routes else tmp_path / "loose"
    path = _write_urdf(urdf_dir / "arm.urdf", {"upper": f"package://{PKG}/meshes/upper.stl"})
    if "ROS_PACKAGE_PATH" in routes:
        (tmp_path / "empty_root").mkdir()
        monkeypatch.setenv("ROS_PACKAGE_PATH", f"{tmp_path / 'empty_root'}:{tmp_path / 'ROS_PACKAGE_PATH'}")
    package_dirs = {PKG: packages["package_dirs"]} if "package_dirs" in routes else None
    robot = Robot.load(path, ee_link="tcp", package_dirs=package_dirs)
    assert robot.mj_model.nmesh == 1 and robot.mj_model.mesh_vertnum[0] == UPPERS[routes[0]][1]
    assert robot.package_dirs == {PKG: packages[routes[0]]}


def test_discardvisual_false_makes_the_visual_meshes_load_and_resolve_too(tmp_path):
    """With the <mujoco> block's discardvisual="false" MuJoCo keeps the <visual> geoms: w2's package:// visual mesh is
    resolved and compiled beside upper's collision mesh."""
    package = _write_package(tmp_path / "ws")
    path = _write_urdf(package / "urdf" / "arm.urdf", {"upper": f"package://{PKG}/meshes/upper.stl"},
                       visual=f"package://{PKG}/meshes/w3.stl", mujoco_block='<compiler discardvisual="false"/>')
    model = Robot.load(path, ee_link="tcp").mj_model
    bodies = [model.body(model.geom_bodyid[g]).name for g in range(model.ngeom)
              if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert sorted(bodies) == ["upper", "w2"] and sorted(model.mesh_vertnum) == [8, 42]


@pytest.mark.parametrize("strippath", [False, True])
def test_meshdir_and_strippath_are_taken_as_mujoco_takes_them(tmp_path, strippath):
    """The <mujoco> block's meshdir: a relative file name (w3.stl) is relative to it; with strippath="true" (MuJoCo's
    own way with ROS URDFs) every file name is cut to its base name and found in meshdir, even that of a package that
    exists nowhere (which MuJoCo compiled before too)."""
    package = _write_package(tmp_path / "ws")
    upper = "package://nowhere/meshes/upper.stl" if strippath else f"package://{PKG}/meshes/upper.stl"
    block = '<compiler meshdir="../meshes" strippath="true"/>' if strippath else '<compiler meshdir="../meshes"/>'
    robot = Robot.load(_write_urdf(package / "urdf" / "arm.urdf", {"upper": upper, "w3": "w3.stl"},
                                   mujoco_block=block), ee_link="tcp")
    assert sorted(robot.mj_model.mesh_vertnum) == [8, 42]
    assert robot.package_dirs == ({} if strippath else {PKG: package})


@pytest.mark.parametrize("case", ["no_package", "no_file", "no_relative_file", "no_file_uri", "collada", "visual_collada",
                                  "scheme"])
def test_a_mesh_that_cannot_be_loaded_is_named_with_its_link_and_the_fix(tmp_path, case):
    """A package found nowhere (the message lists package_dirs, ROS_PACKAGE_PATH and the directories searched, and how to
    pass the package), a file missing from its package, from the URDF's directory or at its file:// path, a Collada
    mesh (MuJoCo reads STL, OBJ, MSH; convert with trimesh), one that discardvisual="false" makes MuJoCo load, and an
    unknown URI scheme: each a ValueError naming the file name as the URDF writes it and its link."""
    package = _write_package(tmp_path / "pkgs")
    (package / "meshes" / "upper.dae").write_text("<COLLADA/>")
    loose = tmp_path / "loose"
    collision, visual, message = {  # the <mesh> file names of upper's collision and w2's visual, the message after "mesh"
        "no_package": ("package://otherpkg/meshes/upper.stl", None,
                       f"'package://otherpkg/meshes/upper.stl' of link upper: ROS package 'otherpkg' not found; "
                       f"searched package_dirs ['{PKG}'], ROS_PACKAGE_PATH (unset) and '{loose}' with its ancestors for a "
                       f"folder 'otherpkg'. Pass package_dirs={{'otherpkg': '/path/to/otherpkg'}} to Robot.load, or add "
                       f"the directory holding otherpkg/ to ROS_PACKAGE_PATH"),
        "no_file": (f"package://{PKG}/meshes/nothere.stl", None,
                    f"'package://{PKG}/meshes/nothere.stl' of link upper resolves to '{package}/meshes/nothere.stl' "
                    f"(package '{PKG}' at '{package}', from package_dirs), which does not exist. Fix the file name, or "
                    f"give the package's directory by package_dirs= or ROS_PACKAGE_PATH"),
        "no_relative_file": ("meshes/upper.stl", None,
                             f"'meshes/upper.stl' of link upper resolves to '{loose}/meshes/upper.stl' (relative to the "
                             f"URDF's directory), which does not exist."),
        "no_file_uri": (f"file://{tmp_path}/upper.stl", None,
                        f"'file://{tmp_path}/upper.stl' of link upper resolves to '{tmp_path}/upper.stl' (a file:// "
                        f"URI), which does not exist."),
        "collada": (f"package://{PKG}/meshes/upper.dae", None,
                    f"'package://{PKG}/meshes/upper.dae' of link upper is a .dae file; MuJoCo reads STL, OBJ and MSH "
                    f"meshes only. Convert it, e.g. trimesh.load('{package}/meshes/upper.dae', force='mesh').export("
                    f"'{package}/meshes/upper.stl') (trimesh reads .dae with pycollada installed), and name the "
                    f"converted file in the URDF"),
        "visual_collada": (f"package://{PKG}/meshes/upper.stl", f"package://{PKG}/meshes/upper.dae",
                           f"'package://{PKG}/meshes/upper.dae' of link w2 is a .dae file; MuJoCo reads STL, OBJ and MSH "
                           f"meshes only."),
        "scheme": ("model://armpkg/meshes/upper.stl", None,
                   "'model://armpkg/meshes/upper.stl' of link upper: unsupported URI scheme 'model://'; expected "
                   "package://PKG/..., file:///... or a path relative to the URDF"),
    }[case]
    block = '<compiler discardvisual="false"/>' if visual else ""
    path = _write_urdf(loose / "arm.urdf", {"upper": collision}, visual=visual, mujoco_block=block)
    with pytest.raises(ValueError) as error:
        Robot.load(path, ee_link="tcp", package_dirs={PKG: package})
    assert str(error.value).startswith(f"urdf_path: '{path}': mesh {message}"), str(error.value)


def test_package_dirs_must_map_names_to_existing_directories(tmp_path):
    """package_dirs of another type than {str: str or Path} is a ValueError, a directory that does not exist a
    FileNotFoundError, each naming the argument."""
    path = _write_urdf(tmp_path / "arm.urdf", {})
    for bad in ([str(tmp_path)], str(tmp_path), {PKG: 3}):
        with pytest.raises(ValueError, match=r"package_dirs: expected a mapping \{package name: directory\}"):
            Robot.load(path, ee_link="tcp", package_dirs=bad)
    with pytest.raises(FileNotFoundError, match=f"package_dirs\\['{PKG}'\\]: directory '{tmp_path}/nothere' does not"):
        Robot.load(path, ee_link="tcp", package_dirs={PKG: tmp_path / "nothere"})


@pytest.mark.parametrize("route", ["package_dirs", "ROS_PACKAGE_PATH"])
def test_description_pickle_and_skill_file_carry_the_package_dirs(tmp_path, monkeypatch, route):
    """A robot whose package only package_dirs (or only this process's ROS_PACKAGE_PATH) finds: its description holds
    {package: directory} as plain strings, and from_description, pickle, deepcopy and a skill file saved and loaded
    without ROS_PACKAGE_PATH rebuild the same robot (same mesh vertices, same description)."""
    package = _write_package(tmp_path / "pkgs")
    path = _write_urdf(tmp_path / "loose" / "arm.urdf", {"upper": f"package://{PKG}/meshes/upper.stl"})
    if route == "package_dirs":
        robot = Robot.load(path, ee_link="tcp", package_dirs={PKG: str(package)})
    else:
        monkeypatch.setenv("ROS_PACKAGE_PATH", str(package.parent))
        robot = Robot.load(path, ee_link="tcp")
        monkeypatch.delenv("ROS_PACKAGE_PATH")
    description = robot.description()
    assert description == {"urdf": str(path), "ee_link": "tcp", "kinematics": "native",
                           "package_dirs": {PKG: str(package)}}
    policy = DMPPolicy(DMP(7, 3, dtype=torch.float64), ComputedTorqueController(robot), dt=0.01, horizon=10)
    skill = load_skill(policy.save(tmp_path / "skill.pt"))
    for copied in (Robot.from_description(description), pickle.loads(pickle.dumps(robot)), copy.deepcopy(robot),
                   skill.robot):
        assert copied.description() == description
        np.testing.assert_array_equal(copied.mj_model.mesh_vert, robot.mj_model.mesh_vert)
    with pytest.raises(ValueError, match=f"ROS package '{PKG}' not found"):
        Robot.from_description({key: value for key, value in description.items() if key != "package_dirs"})
