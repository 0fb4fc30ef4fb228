"""The names the CLI offers as choices, without importing what they name.

The twin's models, the simulator's scenarios, sea states and receivers, and the evaluation's
campaign sizes are dicts in modules that import numpy and numba (a second of CPU, ~90 MB):
``propwatch status --help`` should not pay for them. tests/test_cli_imports.py checks these
tuples against the dicts' keys.
"""

MODEL_NAMES = ("kinematic", "otter")  # services.twin.models.MODELS
SCENARIO_NAMES = ("lawnmower", "s-turn", "straight")  # services.sim.scenarios.SCENARIOS
SEA_STATE_NAMES = ("calm", "moderate", "rough")  # services.sim.sea.SEA_STATES
RECEIVER_NAMES = ("ideal", "typical", "typical-1hz")  # services.sim.receiver.RECEIVERS
CAMPAIGN_SIZES = ("full", "small")  # services.evaluation.campaign.DURATIONS
