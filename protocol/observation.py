"""Observation key names: the one place they are spelled.

Every producer (the simulated tasks, recorded demos) and every consumer (backbones, the DynaMem middleware, the
offline cache) names the keys of an observation dict with these constants:

==================  ===========================================================================================
``IMAGE_KEY``       agent-view camera, (H, W, 3) uint8, right side up; the frames DynaMem's memory is built from
``WRIST_IMAGE_KEY`` wrist camera, (H, W, 3) uint8
``STATE_KEY``       proprio state, float32: eef position 3 + eef axis-angle 3 + gripper qpos 2
``JOINT_POS_KEY``   arm joint positions, float32 (7,)
``PREV_ACTION_KEY`` the previously *executed* action, float32 (D,), zeros at step 0
``PROMPT_KEY``      the task instruction, str
==================  ===========================================================================================

Keys under ``privileged/`` carry simulator truth for scripted experts only; keys under ``memory/`` are written
by the DynaMem middleware for the backbone (never sent by a client).
"""

from __future__ import annotations

__all__ = [
    "IMAGE_KEY",
    "IMAGE_KEYS",
    "JOINT_POS_KEY",
    "MEMORY_PREFIX",
    "PREV_ACTION_KEY",
    "PRIVILEGED_PREFIX",
    "PROMPT_KEY",
    "STATE_KEY",
    "WRIST_IMAGE_KEY",
]

IMAGE_KEY = "observation/image"
WRIST_IMAGE_KEY = "observation/wrist_image"
STATE_KEY = "observation/state"
JOINT_POS_KEY = "observation/joint_pos"
PREV_ACTION_KEY = "observation/prev_action"
PROMPT_KEY = "prompt"

IMAGE_KEYS = (IMAGE_KEY, WRIST_IMAGE_KEY)
"""The camera keys, agent view first."""

PRIVILEGED_PREFIX = "privileged/"
MEMORY_PREFIX = "memory/"
