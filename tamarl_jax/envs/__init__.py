"""The multi-arm maintenance environment.

- :mod:`.tasks`: the task DAG; :mod:`.scene`: the generated MJX scene (config in :mod:`.scene_config`).
- :mod:`.config`: :class:`EnvConfig` and :func:`make_env_config`.
- :mod:`.env`: :func:`make_env`, :class:`MultiArmEnv`, :class:`Action`, :class:`EnvState`.
- :mod:`.coordinator`: assignment of ready processes to free arms; :mod:`.rewards`: rewards, flags and
  metrics; :mod:`.observations`: observation layouts and NaN checks; :mod:`.safety`: the safety layer;
  :mod:`.render`: headless rendering; :mod:`.arm_ik`: host-side tip IK for scripted policies.

The names below are imported lazily (PEP 562), so that ``from tamarl_jax.envs import render`` can
still set ``MUJOCO_GL`` before anything imports mujoco.
"""

import importlib

_EXPORTS = {
    "COORDINATORS": "config",
    "EnvConfig": "config",
    "make_env_config": "config",
    "TaskState": "coordinator",
    "apply_learned_assignment": "coordinator",
    "greedy_assign": "coordinator",
    "topology_assign": "coordinator",
    "METRICS": "rewards",
    "Action": "env",
    "EnvState": "env",
    "MultiArmEnv": "env",
    "make_env": "env",
    "NonFiniteError": "observations",
    "check_finite": "observations",
}


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))


__all__ = sorted(_EXPORTS)
