"""Ready-made models: the seed's examples and others."""

from .flexible_pendulum import flexible_pendulum as flexible_pendulum
from .four_bar import four_bar as four_bar
from .four_bar import four_bar_3d as four_bar_3d
from .four_bar import four_bar_configuration as four_bar_configuration
from .rigid_pendulum import rigid_pendulum as rigid_pendulum
from .rigid_pendulum import rigid_pendulum_period as rigid_pendulum_period

#: Scenes by name, for the command line.
SCENES = {"rigid_pendulum": rigid_pendulum, "flexible_pendulum": flexible_pendulum,
          "four_bar": four_bar, "four_bar_3d": four_bar_3d}
