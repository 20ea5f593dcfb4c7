"""MuJoCo simulator backend: our own Go2 MJCF, terrains, batched stepping, the named state."""

from backends.mujoco.backend import MujocoBackend

__all__ = ["MujocoBackend"]
