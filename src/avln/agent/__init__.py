"""The reference VLN agent (HAMT-like) and its training.

Inference API used by the evaluation harness::

    from avln.agent import load_reference
    ref = load_reference()                      # ReferenceModels(vit, agent, meta)
    state = ref.agent.start(item.instruction, start_viewpoint)
    action = ref.agent.act(state, pano_features, candidates, heading, elevation)   # index or -1 = STOP
"""

from .checkpoint import ReferenceModels, load_hamt_vit, load_reference, save_reference, strip_hamt_prefixes
from .env import MAX_STEPS, STOP, SUCCESS_RADIUS, NavEnv, Observation, R2RTask
from .model import AgentConfig, EpisodeState, NavAgent, StepBatch, collate_steps, make_step_input
from ..text import Tokenizer

__all__ = [
    "AgentConfig", "EpisodeState", "MAX_STEPS", "NavAgent", "NavEnv", "Observation", "R2RTask",
    "ReferenceModels", "STOP", "SUCCESS_RADIUS", "StepBatch", "Tokenizer", "collate_steps", "load_hamt_vit",
    "load_reference", "make_step_input", "save_reference", "strip_hamt_prefixes",
]
