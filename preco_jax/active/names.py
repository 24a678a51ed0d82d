"""The active experiment's names, importable without JAX (the binaries define their flags
from them before anything heavy loads): its strategies and its sizes."""

# Actor strategies (paper Section 6.3): independent and correlated noise, the Rényi-entropy
# (AxEnt) and task (AxTask) planners, and the scripted grasp.
STRATEGIES = ("indnoise", "cornoise", "axent", "axtask", "grasp")
PLANNING = ("axent", "axtask")
DISPLAY = {
    "indnoise": "IndNoise",
    "cornoise": "CorNoise",
    "axent": "AxEnt",
    "axtask": "AxTask",
    "grasp": "Grasp",
}
# The rows of ``sizes.SIZES``, which checks that it defines exactly these.
SIZE_NAMES = ("smoke", "small", "medium", "paper")
