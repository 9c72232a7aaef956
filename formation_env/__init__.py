"""formation-env: leader-follower formations of specialised nonholonomic robots that switch
leader as they cross task zones (Gymnasium / PettingZoo)."""

from formation_env.scenario import Scenario, builtin_scenarios, load_scenario
from formation_env.sim import Simulation

__all__ = ["Scenario", "Simulation", "builtin_scenarios", "load_scenario"]
__version__ = "0.1.0"
