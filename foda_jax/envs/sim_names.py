"""Names of the simulator-backed tasks (kept import-free so listing is cheap).

Our names are the ones stored in configs, run directories and result tables;
the simulators' own spellings (MuJoCo Playground's ``CheetahRun``, MetaWorld's
``reach-v3``) are accepted as aliases by :mod:`foda_jax.envs.registry`.
"""
import functools
from typing import Dict, Tuple

BRAX = ("ant", "halfcheetah", "hopper", "humanoid", "humanoidstandup",
        "inverted_pendulum", "inverted_double_pendulum", "pusher", "reacher", "walker2d")

# MuJoCo Playground DM Control suite: our name -> Playground's registry name.
DMC_TO_PLAYGROUND = {
    "acrobot-swingup": "AcrobotSwingup", "acrobot-swingup-sparse": "AcrobotSwingupSparse",
    "ball-in-cup-catch": "BallInCup", "cartpole-balance": "CartpoleBalance",
    "cartpole-balance-sparse": "CartpoleBalanceSparse", "cartpole-swingup": "CartpoleSwingup",
    "cartpole-swingup-sparse": "CartpoleSwingupSparse", "cheetah-run": "CheetahRun",
    "finger-spin": "FingerSpin", "finger-turn-easy": "FingerTurnEasy",
    "finger-turn-hard": "FingerTurnHard", "fish-swim": "FishSwim", "hopper-hop": "HopperHop",
    "hopper-stand": "HopperStand", "humanoid-stand": "HumanoidStand",
    "humanoid-walk": "HumanoidWalk", "humanoid-run": "HumanoidRun",
    "pendulum-swingup": "PendulumSwingup", "point-mass-easy": "PointMass",
    "reacher-easy": "ReacherEasy", "reacher-hard": "ReacherHard",
    "swimmer-swimmer6": "SwimmerSwimmer6", "walker-run": "WalkerRun",
    "walker-stand": "WalkerStand", "walker-walk": "WalkerWalk",
}
DMC = tuple(DMC_TO_PLAYGROUND)
PLAYGROUND_TO_DMC: Dict[str, str] = {pg: ours for ours, pg in DMC_TO_PLAYGROUND.items()}

# MetaWorld: our name is MetaWorld's without its version suffix (reach <-> reach-v3).
METAWORLD_SUFFIX = "-v3"


@functools.lru_cache(maxsize=None)
def metaworld_tasks() -> Tuple[str, ...]:
    """Our names of every MT1 task of the installed metaworld, in MetaWorld's order.

    Read from ``metaworld.MT1.ENV_NAMES`` (50 names in metaworld 3.0.0) with
    :data:`METAWORLD_SUFFIX` dropped; () when metaworld is not installed. The
    first call imports metaworld (about a second) but builds no MuJoCo model.
    """
    try:
        import metaworld
    except ImportError:
        return ()
    return tuple(name[:-len(METAWORLD_SUFFIX)] for name in metaworld.MT1.ENV_NAMES
                 if name.endswith(METAWORLD_SUFFIX))
