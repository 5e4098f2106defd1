"""Ready-made models: the seed's examples and others."""

from .flexible_pendulum import flexible_pendulum as flexible_pendulum
from .rigid_pendulum import rigid_pendulum as rigid_pendulum
from .rigid_pendulum import rigid_pendulum_period as rigid_pendulum_period

#: Scenes by name, for the command line.
SCENES = {"rigid_pendulum": rigid_pendulum, "flexible_pendulum": flexible_pendulum}
