"""formation-env: leader-follower formations of specialised nonholonomic robots that switch
leader as they cross task zones (Gymnasium / PettingZoo).

Importing the package registers every built-in scenario in PettingZoo's registry as
``formation_env/<scenario>-v1``, e.g. ``pettingzoo.make("parallel", "formation_env/paper-v1")``.
Note that ``formation_env.env`` is the AEC factory; the module of that name is
``formation_env.env`` in ``sys.modules`` (``from formation_env.envs.parallel import ...`` works).
"""

from formation_env import wrappers  # noqa: E402
from formation_env.core.simulation import Simulation
from formation_env.envs.parallel import env, parallel_env, register_builtin_scenarios
from formation_env.policies import ReferencePolicy
from formation_env.scenario import Scenario, builtin_scenarios, load_scenario
from formation_env.scenario.generate import generate_scenario

register_builtin_scenarios()
wrappers.register_gym_envs()

__all__ = ["ReferencePolicy", "Scenario", "Simulation", "builtin_scenarios", "env",
           "generate_scenario", "load_scenario", "parallel_env", "wrappers"]
__version__ = "0.2.0"

# Batched envs for training (issue 5); the SB3 VecEnv imports stable-baselines3 on first use.
from formation_env.envs.batched import BatchedFormationEnv, make_sb3_vec_env  # noqa: E402

__all__ += ["BatchedFormationEnv", "make_sb3_vec_env"]
