"""Names of the simulator-backed tasks (kept import-free so listing is cheap)."""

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

# MetaWorld v3 names of the paper's six tasks (plus a cheap one for tests).
METAWORLD = ("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep",
             "hammer", "reach")
