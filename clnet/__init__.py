"""clnet from Python: the CLI's commands as functions (docs/API.md).

    import clnet
    scene = clnet.load_scene("symmetry-sim", seed=3)
    result = clnet.train(scene, steps=10, no_record=True)        # or transport="zenoh"
    result.halted, result.L_final, result.error_final

The options are the CLI's, by the same names (``clnet train --help``); the lower-level
pieces (Physics, Trainer, TrainConfig, make_agents) are in physics_server and supervisor.
"""
from clnet.api import load_scene, relax, scene_from_dict, train
from clnet.options import OptionError
from clnet.results import RelaxResult, TrainResult

__all__ = ["load_scene", "scene_from_dict", "train", "relax", "TrainResult", "RelaxResult", "OptionError"]
