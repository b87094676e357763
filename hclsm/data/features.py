"""The PushT dataset schema: lerobot/pusht's features plus observation.environment_state."""

from hclsm.envs.pusht_sim import ENV_STATE_DIM

PUSHT_FPS = 10
IMAGE_KEY = "observation.image"
STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
ACTION_KEY = "action"
IMAGE_SHAPE = (96, 96, 3)
TASK = "Push the T-shaped block onto the T-shaped target."
ACTION_LOW, ACTION_HIGH = 0.0, 512.0

_MOTORS = {"motors": ["motor_0", "motor_1"]}
PUSHT_FEATURES = {
    IMAGE_KEY: {"dtype": "video", "shape": IMAGE_SHAPE, "names": ["height", "width", "channel"]},
    STATE_KEY: {"dtype": "float32", "shape": (2,), "names": _MOTORS},
    ENV_STATE_KEY: {"dtype": "float64", "shape": (ENV_STATE_DIM,), "names": None},
    ACTION_KEY: {"dtype": "float32", "shape": (2,), "names": _MOTORS},
    "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
    "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    "next.done": {"dtype": "bool", "shape": (1,), "names": None},
}
# What any PushT dataset (ours or lerobot/pusht) must have for training; ENV_STATE_KEY is optional.
REQUIRED_KEYS = (IMAGE_KEY, STATE_KEY, ACTION_KEY, "next.reward")
