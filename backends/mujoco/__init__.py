"""MuJoCo simulator backend: our own Go2 MJCF, terrains, batched stepping, the named state."""

from lapp_backends.mujoco.backend import MujocoBackend

__all__ = ["MujocoBackend"]
