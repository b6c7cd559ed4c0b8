"""Family name -> robosuite env class (imports robosuite; used by :class:`MimicGenSimEnv`)."""

from lada.sim.mimicgen.coffee import CoffeeEnv
from lada.sim.mimicgen.stack import StackEnv
from lada.sim.mimicgen.stack_three import StackThreeEnv
from lada.sim.mimicgen.three_piece_assembly import ThreePieceAssemblyEnv
from lada.sim.mimicgen.threading_env import ThreadingEnv

FAMILY_ENVS = {"Coffee": CoffeeEnv, "Stack": StackEnv, "StackThree": StackThreeEnv,
               "Threading": ThreadingEnv, "ThreePieceAssembly": ThreePieceAssemblyEnv}
