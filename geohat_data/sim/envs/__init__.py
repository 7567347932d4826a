"""Built-in offline ManiSkill scenes with the MS-HAB subtask interface.

Importing this package registers `GeoHAT-PickCube-v0`, `GeoHAT-PlaceCube-v0`,
`GeoHAT-OpenDrawer-v0` and `GeoHAT-CloseDrawer-v0` (Fetch, built from primitives: nothing is
downloaded).
"""

from geohat_data.sim.envs.drawer import GeoHATCloseDrawerEnv, GeoHATOpenDrawerEnv
from geohat_data.sim.envs.table import GeoHATPickCubeEnv, GeoHATPlaceCubeEnv

BUILTIN_ENV_IDS = {
    "pick": "GeoHAT-PickCube-v0",
    "place": "GeoHAT-PlaceCube-v0",
    "open": "GeoHAT-OpenDrawer-v0",
    "close": "GeoHAT-CloseDrawer-v0",
}

__all__ = [
    "BUILTIN_ENV_IDS",
    "GeoHATCloseDrawerEnv",
    "GeoHATOpenDrawerEnv",
    "GeoHATPickCubeEnv",
    "GeoHATPlaceCubeEnv",
]
