"""The edges of avln: what an agent, a panorama source, a backbone and a cost model must provide.

Every piece that plugs into the harness is described here as a ``typing.Protocol``, so a user's HAMT,
DUET or rule-based agent, a MatterSim / habitat-sim / embedded-world panorama source and a timm or own ViT
all meet the same contract. Data flows one way:

    task (instruction, goal, step limit) + environment (graph, panoramas)
        -> adaptive encoder (features, zero rows for views it did not compute)
        -> agent (typed actions) -> metrics

The module imports nothing of avln beyond geometry, so mechanisms, encoder, agents and worlds can all
depend on it without depending on each other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence, Union, runtime_checkable

import numpy as np

from .geometry import Candidate

# ------------------------------------------------------------------ actions


@dataclass(frozen=True)
class Move:
    """Go to ``candidates[candidate]`` of the current observation (one graph edge)."""

    candidate: int


@dataclass(frozen=True)
class Jump:
    """DUET-style global action: go to any known node (visited, or seen as a candidate). The environment
    walks the shortest path there over the edges the agent has observed (those with a visited endpoint,
    ``avln.episodes.observed_path``); it counts as one decision against the step limit and its whole path
    enters the trajectory (and TL)."""

    viewpoint: str


@dataclass(frozen=True)
class Stop:
    """End the episode here; ``object_id`` names the chosen object on grounding tasks (REVERIE/SOON)."""

    object_id: str | None = None


Action = Union[Move, Jump, Stop]


def as_action(value: Any) -> Action:
    """Accept the legacy integer convention (candidate index, -1 = STOP) next to typed actions."""
    if isinstance(value, (Move, Jump, Stop)):
        return value
    if isinstance(value, (int, np.integer)):
        return Stop() if int(value) < 0 else Move(int(value))
    raise TypeError(f"an agent must return Move, Jump or Stop (or an int candidate / -1), got {value!r}")


# ------------------------------------------------------------------ observations


@dataclass(frozen=True)
class EpisodeStart:
    """What an agent is told when an episode begins. Exactly the fields its task has are set: an R2R
    instruction, a CVDN dialog history, a REVERIE/SOON target description."""

    episode_id: str
    scan: str
    viewpoint: str
    heading: float
    instruction: str | None = None
    dialog: tuple[tuple[str, str], ...] | None = None  # (speaker, utterance) turns, oldest first
    target: str | None = None
    max_steps: int = 15
    #: seed of this episode, from (run seed, episode id): an agent that samples draws from it, so results
    #: do not depend on episode order
    seed: int = 0

    @property
    def text(self) -> str:
        """One string for text-only agents: the instruction, the target, or the dialog joined in order."""
        if self.instruction is not None:
            return self.instruction
        if self.target is not None:
            return self.target
        return " ".join(u for _, u in (self.dialog or ()))


@dataclass(frozen=True)
class ObjectCandidate:
    """An object visible from the current viewpoint (grounding tasks), in the view that sees most of it:
    ``box`` its 2D box there (x0, y0, x1, y1, normalised to [0, 1], y down), ``distance`` metres from the
    camera. ``label`` (its category) is for people and tests; avln's grounding heads do not read it."""

    object_id: str
    view_index: int
    label: str = ""
    box: tuple[float, float, float, float] | None = None
    distance: float | None = None


@dataclass
class StepObservation:
    """One decision's input. ``features`` is (36, D) with zero rows for views the encoder did not compute
    (masked by k-extension); ``view_status`` says per view how its row was made (see
    ``avln.encoder.ViewStatus``: 0 full, 1 exited, 2 cached, 3 masked), for agents that care."""

    episode_id: str
    scan: str
    viewpoint: str
    heading: float
    elevation: float
    step: int  # decisions taken so far
    candidates: list[Candidate]
    features: np.ndarray
    view_status: np.ndarray | None = None
    #: nodes a Jump may target: every visited viewpoint and every candidate seen so far
    known_nodes: tuple[str, ...] = ()
    objects: tuple[ObjectCandidate, ...] = ()


# ------------------------------------------------------------------ agents


@runtime_checkable
class Agent(Protocol):
    """A navigation policy over batches of episodes (a batch of one is the common case at evaluation).

    ``start`` returns one opaque state per episode; ``act`` gets the states and this step's observations
    of the episodes still running (same order, a sub-list of the started ones) and returns one action each.
    An agent owns its states: the harness never looks inside them.
    """

    def start(self, episodes: Sequence[EpisodeStart]) -> list[Any]: ...

    def act(self, states: Sequence[Any], observations: Sequence[StepObservation]) -> list[Action]: ...


# ------------------------------------------------------------------ panoramas


@runtime_checkable
class PanoramaSource(Protocol):
    """uint8 (36, H, W, 3) views of a viewpoint in avln's view order (``avln.geometry``: index =
    elevation row * 12 + heading step, rows -30 / 0 / +30 degrees)."""

    def panorama(self, scan: str, viewpoint: str) -> np.ndarray: ...


@runtime_checkable
class LabelledPanoramaSource(PanoramaSource, Protocol):
    """A source that also gives free per-view labels (the embedded world; used to pretrain its ViT)."""

    def labels(self, scan: str, viewpoint: str) -> Mapping[str, Any]: ...


@runtime_checkable
class FeatureSource(Protocol):
    """Precomputed (36, D) features of a viewpoint (an HDF5 feature file, a feature bank): what an agent
    trained on pre-extracted features reads when no backbone runs."""

    def __call__(self, scan: str, viewpoint: str) -> np.ndarray: ...


# ------------------------------------------------------------------ backbones and their cost


@runtime_checkable
class Backbone(Protocol):
    """Any visual encoder the adaptive encoder can run: one (N, D) feature per image."""

    depth: int
    embed_dim: int

    def forward_features(self, x: Any) -> Any: ...


@runtime_checkable
class EarlyExitBackbone(Backbone, Protocol):
    """A backbone with the MuE exit (budgeted batch) and per-layer states for feature banks."""

    def forward_early_exit(self, x: Any, thresholds: Any, min_layers: int = 1, start: Any = None) -> Any: ...

    def forward_layers(self, x: Any, with_probe: bool = False) -> tuple: ...


@runtime_checkable
class ProbingBackbone(Backbone, Protocol):
    """A backbone that exposes its first block's states: the LSH cache's ``vit1`` metric compares them."""

    def first_layer_states(self, x: Any) -> tuple[Any, Any]: ...


@runtime_checkable
class CostModel(Protocol):
    """Analytic MACs of one view as a function of the blocks it ran (``avln.compute``); ViTs and CNNs
    both implement it, so compute is priced the same way whatever the backbone."""

    depth: int

    def view_macs(self, layers: int, convention: str = "paper", with_head: bool = False) -> int: ...

    def first_layer_macs(self) -> int: ...

    def exit_check_macs(self) -> int: ...

    def flop_counter_flops(self, layers: int) -> int: ...


# ------------------------------------------------------------------ what an agent factory returns


@dataclass
class AgentBundle:
    """What ``--agent package.module:factory`` returns: the agent and what feeds it.

    Either ``backbone`` (a model the adaptive encoder runs on the source's panoramas: any width, any depth;
    early exit needs :class:`EarlyExitBackbone`) or ``features`` (precomputed features: only base and
    k-extension apply, nothing is encoded). ``preprocess`` turns uint8 (N, H, W, 3) into the backbone's
    input (default: ImageNet normalisation at the source's resolution). ``meta`` is recorded in reports.
    """

    agent: Agent
    backbone: Backbone | None = None
    features: FeatureSource | None = None
    preprocess: Any = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.backbone is None) == (self.features is None):
            raise ValueError("an AgentBundle needs exactly one of backbone= or features=")
        if not isinstance(self.agent, Agent):
            raise TypeError(f"{type(self.agent).__name__} is not an avln Agent: it needs start(episodes) and "
                            "act(states, observations)")


@dataclass(frozen=True)
class AgentContext:
    """What the harness hands an agent factory: where the data is and what the user passed."""

    world_dir: str
    checkpoint: str | None = None
    image_size: tuple[int, int] | None = None  # (H, W) of the panorama source's views, when known
    options: Mapping[str, str] = field(default_factory=dict)  # ``--agent-option key=value`` pairs
    #: where the factory should put its models (``--device``, resolved: ``cpu``, ``cuda:0`` ...; see
    #: :mod:`avln.device`). The harness moves a returned backbone there itself; an agent that ignores it
    #: runs on the CPU, reading the CPU features the encoder hands it
    device: str = "cpu"
