"""Skill files: a skill policy saved so that a new process runs it again, in a format whose loading runs no code.

A skill (DESIGN.md, "Skills"; Peters & Schaal, ICONIP 2007, Fig. 1) is a primitive, its exploration and its
executor on a robot. :func:`save_skill` writes one with ``torch.save`` as a plain dict of tensors, numbers, strings,
lists and dicts, which ``torch.load(path, weights_only=True)`` reads back without unpickling any class;
:func:`load_skill` then rebuilds the modules from it, each class looked up by name in an explicit registry of the
classes this module knows (never by importing a name found in the file).

Format ``("mpskills-skill", 1)``; the top-level dict::

    format          "mpskills-skill"
    format_version  1 (a reader refuses a newer version)
    policy          {"class": "DMPPolicy" | "TaskSpaceDMPPolicy", "dt": float, "horizon": int,
                     "start_from_state": bool, "dynamics": "robot" | "sim",
                     "coupling_std": Tensor [width] or None (per-step exploration),
                     "posture": Tensor [3, T, n_dofs] or None (TaskSpaceDMPPolicy's null-space joint path)}
    primitive       {"class": "DMP" | "RhythmicDMP" | "PoseDMP" | "QuaternionDMP", "settings": {...},
                     "parameter_names": [str, ...], "state_dict": {...}}
    search          {"class": "GaussianSearch" | "CandidateSearch", "settings": {...}, "state_dict": {...}} or None
    controller      {"class": "ComputedTorqueController" | "PDGravityController" | "OperationalSpaceController"
                     | "LearnedOSC", "settings": {...}, "state_dict": {...}}
    robot           Robot.description(): {"urdf": shipped name or absolute path, "ee_link": str, "kinematics": str,
                     "package_dirs": {str: str} only where meshes are named package://PKG/...}
    task            registered task name for mpskills.sim.make_env, or None
    env_kwargs      that task's keyword arguments (plain values; "robot" the robot's "urdf" entry)
    metadata        plain dict (e.g. a run's evaluation protocol and results)

``settings`` are the constructor arguments that are not tensors: for a DMP ``n_dofs, n_basis, alpha_z, beta_z,
alpha_x, amplitude_scaling`` (RhythmicDMP: ``r0, r_start, alpha_r`` too; PoseDMP and QuaternionDMP: no
``n_dofs``); for the operational-space controller ``metric, task, axes, null_space, clip_torques``; for the
learned one ``posture_input, min_std, ridge, ess_fraction`` and ``task``, the settings entry ``{"class",
"settings"}`` of its analytical task controller, whose state is in the learned one's ``state_dict`` (prefix
``task.``); for a ``GaussianSearch`` ``covariance, learn_std``; for a ``CandidateSearch`` (an ask/tell learner's
batch) ``batch_size`` and ``search``, the settings entry of the distribution it wraps (state prefix ``search.``).
Everything else — weights, goal, start, ``tau``, amplitude flags, search mean and scale, every gain
(``kp, kd, q_rest``, and the operational-space controller's ``kp_null, kd_null, singular_threshold`` as its
extra state), the learned controller's fields and local models — is in the state dicts, as CPU tensors of the
modules' dtypes (``load_skill(map_location="cuda")`` puts them on a GPU). Callables (a metric ``N(q)``, a
null-space function) cannot be saved.

Example (save a joint-space skill with its task, load it, and make its env)::

    >>> import tempfile, torch
    >>> from mpskills.control import ComputedTorqueController
    >>> from mpskills.policies import DMPPolicy, load_skill
    >>> from mpskills.primitives import DMP
    >>> robot = Robot.load("planar3")
    >>> policy = DMPPolicy(DMP(3, 5, dtype=torch.float64), ComputedTorqueController(robot), dt=0.01, horizon=50)
    >>> path = policy.save(Path(tempfile.mkdtemp()) / "skill.pt", task="via_point", env_kwargs={"horizon": 50})
    >>> skill = load_skill(path)
    >>> skill.env_kwargs, type(skill.policy).__name__
    ({'robot': 'planar3', 'horizon': 50}, 'DMPPolicy')
    >>> skill.make_env(num_envs=4).batch_size
    torch.Size([4])
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch

from mpskills.control import ComputedTorqueController, LearnedOSC, OperationalSpaceController, PDGravityController
from mpskills.primitives import DMP, PoseDMP, QuaternionDMP, RhythmicDMP
from mpskills.robots import Robot

from .dmp_policy import DMPPolicy
from .search import CandidateSearch, GaussianSearch
from .task_space import TaskSpaceDMPPolicy

FORMAT = "mpskills-skill"
FORMAT_VERSION = 1

_POLICIES = {"DMPPolicy": DMPPolicy, "TaskSpaceDMPPolicy": TaskSpaceDMPPolicy}
_PRIMITIVES = {"DMP": DMP, "RhythmicDMP": RhythmicDMP, "QuaternionDMP": QuaternionDMP, "PoseDMP": PoseDMP}
_SEARCHES = {"GaussianSearch": GaussianSearch, "CandidateSearch": CandidateSearch}
_CONTROLLERS = {"ComputedTorqueController": ComputedTorqueController, "PDGravityController": PDGravityController,
                "OperationalSpaceController": OperationalSpaceController, "LearnedOSC": LearnedOSC}
_RESERVED_ENV_KWARGS = ("num_envs", "device")  # chosen when the env is made (Skill.make_env)


@dataclass
class Skill:
    """A loaded skill file: the rebuilt policy and how to make its environment.

    ``policy``: the ``DMPPolicy`` / ``TaskSpaceDMPPolicy`` with its primitive, search distribution (or per-step
    exploration), controller and robot, on the device of the loaded tensors; it draws its exploration from the
    env's episode keys (as the saved one did), or from torch's global generator for inputs without keys (a
    policy's own ``generator`` is not saved). ``task``, ``env_kwargs``, ``metadata``: as saved
    (``env_kwargs["robot"]`` names the policy's robot).
    """

    policy: DMPPolicy | TaskSpaceDMPPolicy
    task: str | None = None
    env_kwargs: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    @property
    def robot(self) -> Robot:
        """The policy's robot (its controller's)."""
        return _robot_of(self.policy.controller)

    def make_env(self, num_envs: int = 1, seed: int | None = None, **overrides):
        """``mpskills.sim.make_env(task, robot=<the policy's robot>, num_envs, seed=seed, **env_kwargs)``,
        ``overrides`` replacing stored keyword arguments (``seed=None`` keeps the stored seed, if any).

        Raises ValueError when the skill was saved without a task.
        """
        if self.task is None:
            raise ValueError("task: this skill was saved without a task (save_skill(..., task=...)); no env to make")
        from mpskills.sim import make_env  # the simulator sits above the policies

        kwargs = {key: value for key, value in self.env_kwargs.items() if key != "robot"}
        kwargs.update(overrides)
        if seed is not None:
            kwargs["seed"] = seed
        return make_env(self.task, robot=self.robot, num_envs=num_envs, **kwargs)


# ---------------------------------------------------------------------------------------------- saving
def save_skill(path, policy, *, task: str | None = None, env_kwargs: dict | None = None,
               metadata: dict | None = None) -> Path:
    """Write ``policy`` (a ``DMPPolicy`` or ``TaskSpaceDMPPolicy``) as a skill file (module docstring); returns the path.

    ``task``: the registered task it runs on (``mpskills.sim.available_tasks()``), ``env_kwargs`` that task's keyword
    arguments without ``num_envs``/``device`` (``"robot"``, if given, must name the policy's robot, and is stored as
    its shipped name or path; ``dynamics_observations=True`` for a policy with ``dynamics="sim"``), ``metadata``
    anything else; all plain values (None, bool, int, float, str, tensors,
    torch dtypes, lists, tuples, dicts with str keys; paths are stored as strings). Written atomically (a temporary
    file, then renamed). Raises ValueError for a policy, primitive, search or controller this format cannot hold
    (with what it can), or an argument that is not plain.
    """
    path = Path(path)
    if not isinstance(policy, tuple(_POLICIES.values())):
        raise ValueError(f"policy: expected one of {list(_POLICIES)}, got {type(policy).__name__}")
    robot = _robot_of(policy.controller)
    description = robot.description()
    env_kwargs, metadata = ({} if env_kwargs is None else env_kwargs), ({} if metadata is None else metadata)
    if not isinstance(env_kwargs, dict) or not isinstance(metadata, dict):
        raise ValueError(f"env_kwargs, metadata: expected dicts, got {type(env_kwargs).__name__}, "
                         f"{type(metadata).__name__}")
    _check_task(task, env_kwargs, robot)
    if task is not None and policy.module.model_inputs and env_kwargs.get("dynamics_observations") is not True:
        raise ValueError("env_kwargs: the policy runs on the simulator's model (dynamics='sim'), whose env needs "
                         "dynamics_observations=True")
    env_kwargs = _plain("env_kwargs", {key: value for key, value in env_kwargs.items() if key != "robot"})
    if task is not None:
        env_kwargs = {"robot": description["urdf"], **env_kwargs}
    metadata = _plain("metadata", metadata)
    module, primitive = policy.module, policy.primitive
    posture = getattr(module.executor, "posture", None)
    content = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy": {
            "class": _name_of(policy, _POLICIES, "policy"),
            "dt": float(module.dt),
            "horizon": int(module.horizon),
            "start_from_state": bool(module.start_from_state),
            "dynamics": "sim" if module.model_inputs else "robot",
            "coupling_std": None if module.coupling_std is None else _cpu(module.coupling_std),
            "posture": None if posture is None else _cpu(posture),
        },
        "primitive": {"class": _name_of(primitive, _PRIMITIVES, "primitive"), "settings": _primitive_settings(primitive),
                      "parameter_names": list(primitive.parameter_names), "state_dict": _state(primitive)},
        "search": None if policy.search is None else {**_search_entry(policy.search),
                                                      "state_dict": _state(policy.search)},
        "controller": {**_controller_entry(policy.controller), "state_dict": _state(policy.controller)},
        "robot": description,
        "task": task,
        "env_kwargs": env_kwargs,
        "metadata": metadata,
    }
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        torch.save(content, temporary)
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def _robot_of(controller) -> Robot:
    """The robot a controller executes on (a learned operational-space controller: its task's)."""
    return controller.task.robot if isinstance(controller, LearnedOSC) else controller.robot


def _name_of(obj, registry: dict, what: str) -> str:
    """The registry name of ``obj``'s exact class; ValueError naming the known classes."""
    name = type(obj).__name__
    if registry.get(name) is not type(obj):
        raise ValueError(f"{what}: a skill file holds one of {list(registry)}, got {type(obj).__qualname__}")
    return name


def _cpu(tensor: torch.Tensor) -> torch.Tensor:
    """A detached CPU copy (the file never aliases the live module and loads on machines without its device)."""
    return tensor.detach().to("cpu", copy=True)


def _state(module: torch.nn.Module) -> dict:
    """``module.state_dict()`` with CPU copies of its tensors."""
    return {key: _cpu(value) if isinstance(value, torch.Tensor) else value for key, value in module.state_dict().items()}


def _discrete_settings(primitive) -> dict:
    return {"n_basis": primitive.n_basis, "alpha_z": primitive.alpha_z, "beta_z": primitive.beta_z,
            "alpha_x": primitive.alpha_x, "amplitude_scaling": primitive.amplitude_scaling}


def _primitive_settings(primitive) -> dict:
    """The constructor's non-tensor arguments of a registered primitive (module docstring)."""
    if isinstance(primitive, PoseDMP):
        settings = _discrete_settings(primitive.position)
        if _discrete_settings(primitive.orientation) != settings:
            raise ValueError("primitive: a PoseDMP whose position and orientation parts have different gains or "
                             "basis cannot be rebuilt from one set of settings")
        return settings
    if isinstance(primitive, QuaternionDMP):
        return _discrete_settings(primitive)
    settings = {"n_dofs": primitive.n_dofs, **_discrete_settings(primitive)}
    if isinstance(primitive, RhythmicDMP):
        settings.update(r0=primitive.r0, r_start=primitive.r_start, alpha_r=primitive.alpha_r)
    return settings


def _search_entry(search) -> dict:
    """``{"class", "settings"}`` of a registered search distribution (module docstring); its state is saved beside it."""
    name = _name_of(search, _SEARCHES, "search")
    if isinstance(search, CandidateSearch):
        return {"class": name, "settings": {"batch_size": search.candidates.shape[0],
                                            "search": _search_entry(search.search)}}
    return {"class": name, "settings": {"covariance": search.covariance,
                                        "learn_std": isinstance(search.log_std, torch.nn.Parameter)}}


def _controller_entry(controller) -> dict:
    """``{"class", "settings"}`` of a registered controller (module docstring); its state is saved beside it."""
    name = _name_of(controller, _CONTROLLERS, "controller")
    if isinstance(controller, LearnedOSC):
        settings = {"task": _controller_entry(controller.task), "posture_input": controller.posture_input,
                    "min_std": controller.min_std, "ridge": controller.ridge, "ess_fraction": controller.ess_fraction}
    elif isinstance(controller, OperationalSpaceController):
        for what in ("metric", "null_space"):
            if callable(getattr(controller, what)):
                raise ValueError(f"controller: a callable {what} cannot be saved in a skill file (code is never "
                                 f"stored); use a named one")
        settings = {"metric": controller.metric, "task": controller.task, "axes": list(controller.axes),
                    "null_space": controller.null_space, "clip_torques": bool(controller.clip_torques)}
    else:
        settings = {}
    return {"class": name, "settings": settings}


def _plain(name: str, value):
    """``value`` with paths as strings, checked to hold only what ``torch.load(weights_only=True)`` reads back."""
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if value is None or isinstance(value, (bool, int, float, str, torch.dtype)):
        return value
    if isinstance(value, torch.Tensor):
        return _cpu(value)
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(f"{name}[{i}]", v) for i, v in enumerate(value))
    if isinstance(value, dict):
        if not all(isinstance(key, str) for key in value):
            raise ValueError(f"{name}: expected str keys, got {[k for k in value if not isinstance(k, str)]!r}")
        return {key: _plain(f"{name}[{key!r}]", v) for key, v in value.items()}
    raise ValueError(f"{name}: expected plain values (None, bool, int, float, str, tensors, torch dtypes, lists, "
                     f"tuples, dicts with str keys), got {type(value).__name__}")


def _check_task(task, env_kwargs: dict, robot: Robot) -> None:
    """A registered task name (or None without env_kwargs); env_kwargs without num_envs/device, naming ``robot``."""
    if task is None:
        if env_kwargs:
            raise ValueError(f"env_kwargs: given without a task ({sorted(env_kwargs)}); pass task=...")
        return
    from mpskills.sim import available_tasks  # the simulator sits above the policies

    if task not in available_tasks():
        raise ValueError(f"task: expected one of {available_tasks()}, got {task!r}")
    reserved = [key for key in _RESERVED_ENV_KWARGS if key in env_kwargs]
    if reserved:
        raise ValueError(f"env_kwargs: {reserved} are chosen when the env is made (Skill.make_env), not stored")
    named = env_kwargs.get("robot")
    if named is None or named is robot:
        return
    if isinstance(named, Robot):
        same = named.description() == robot.description()
    elif isinstance(named, (str, os.PathLike)):
        same = (str(named) == robot.description()["urdf"]
                or Path(named).suffix == ".urdf" and Path(named).resolve() == robot.urdf_path.resolve())
    else:
        same = False
    if not same:
        raise ValueError(f"env_kwargs['robot']: expected the policy's robot ({robot.description()['urdf']!r}, or "
                         f"omitted), got {named!r}")


# ---------------------------------------------------------------------------------------------- loading
def load_skill(path, *, map_location=None) -> Skill:
    """Read a skill file (module docstring) with ``torch.load(weights_only=True)`` and rebuild its policy.

    ``map_location``: as ``torch.load``'s; the modules take the dtypes and devices of their loaded tensors.
    Raises FileNotFoundError for a missing file, ValueError naming the file for one that is not a skill file, is of
    a newer format version, or names a class or setting this version does not know.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: skill file {str(path)!r} does not exist")
    try:
        content = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # not a torch file, or one holding objects outside the plain types
        raise ValueError(f"path: {str(path)!r} cannot be read as an {FORMAT} file (torch.load(weights_only=True) "
                         f"failed: {type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})") from None
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        found = content.get("format") if isinstance(content, dict) else type(content).__name__
        raise ValueError(f"path: {str(path)!r} is not an {FORMAT} file (expected a dict with format={FORMAT!r}, "
                         f"got {found!r})")
    version = content.get("format_version")
    if not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        raise ValueError(f"path: {str(path)!r} has {FORMAT} format version {version!r}; this mpskills reads versions "
                         f"1 to {FORMAT_VERSION} (a newer file needs a newer mpskills)")
    try:
        policy = _build_policy(content)
    except KeyError as error:
        raise ValueError(f"path: {str(path)!r}: the {FORMAT} file lacks the entry {error}") from None
    except ValueError as error:
        raise ValueError(f"path: {str(path)!r}: {error}") from None
    return Skill(policy, content["task"], content["env_kwargs"], content["metadata"], version)


def _lookup(registry: dict, entry: dict, what: str) -> type:
    name = entry["class"]
    if name not in registry:
        raise ValueError(f"{what}: unknown class {name!r}; this version knows {list(registry)}")
    return registry[name]


def _restored(module: torch.nn.Module, state: dict) -> torch.nn.Module:
    """``module`` with the tensors of ``state`` as its own (their dtypes and devices) and its extra state set.

    What the state leaves out (a non-persistent buffer, e.g. ``ComputedTorqueController.damping``) follows the
    stored tensors' device, and their dtype where they share one, as it followed the saved module's ``.to()``."""
    floats = [value for value in state.values() if isinstance(value, torch.Tensor) and value.is_floating_point()]
    if floats:
        dtypes = {value.dtype for value in floats}
        module.to(device=floats[0].device, dtype=dtypes.pop() if len(dtypes) == 1 else None)
    module.load_state_dict(state, assign=True)
    return module


def _build_primitive(entry: dict):
    cls, state = _lookup(_PRIMITIVES, entry, "primitive"), entry["state_dict"]
    like = next(value for value in state.values() if isinstance(value, torch.Tensor) and value.is_floating_point())
    primitive = _restored(cls(**entry["settings"], dtype=like.dtype, device=like.device), state)
    primitive.parameter_names = entry["parameter_names"]
    return primitive


def _new_controller(entry: dict, robot: Robot, state: dict):
    """A registered controller of ``entry``'s settings (its gains and models as in ``state``, set afterwards)."""
    cls, settings = _lookup(_CONTROLLERS, entry, "controller"), dict(entry["settings"])
    if cls is LearnedOSC:
        task = _new_controller(settings.pop("task"), robot, {})
        if not isinstance(task, OperationalSpaceController):
            raise ValueError(f"controller: a LearnedOSC's task must be an OperationalSpaceController, got "
                             f"{type(task).__name__}")
        return LearnedOSC(task, state["centres"], **settings)
    if cls is OperationalSpaceController:
        return OperationalSpaceController(robot, **settings)
    return cls(robot, kp=state["kp"], kd=state["kd"], **settings)


def _new_search(entry: dict, state: dict, prefix: str = ""):
    """A registered search distribution of ``entry``'s settings (its state as in ``state``, set afterwards)."""
    cls, settings = _lookup(_SEARCHES, entry, "search"), dict(entry["settings"])
    if cls is CandidateSearch:
        return CandidateSearch(_new_search(settings.pop("search"), state, f"{prefix}search."), **settings)
    return GaussianSearch(state[f"{prefix}mean"], 1.0, **settings)


def _build_policy(content: dict):
    robot = Robot.from_description(content["robot"])
    primitive = _build_primitive(content["primitive"])
    entry = content["controller"]
    controller = _restored(_new_controller(entry, robot, entry["state_dict"]), entry["state_dict"])
    search = content["search"]
    if search is not None:
        search = _restored(_new_search(search, search["state_dict"]), search["state_dict"])
    settings = content["policy"]
    cls = _lookup(_POLICIES, settings, "policy")
    kwargs = dict(search=search, coupling_std=settings["coupling_std"], start_from_state=settings["start_from_state"],
                  dynamics=settings["dynamics"])
    if cls is TaskSpaceDMPPolicy and settings["posture"] is not None:
        kwargs["posture"] = tuple(settings["posture"].unbind(0))
    return cls(primitive, controller, settings["dt"], settings["horizon"], **kwargs)


__all__ = ["FORMAT", "FORMAT_VERSION", "Skill", "load_skill", "save_skill"]
