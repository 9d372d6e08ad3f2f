"""The smallest SUMO scene that still has vehicle pairs: one definition for the tests
that simulate (test_sim, test_fuzz, test_cli_errors)."""

from acoid_jax.sim import Demand, ScenarioSpec, StaticConfig

TINY_SCENE = ScenarioSpec(
    name="tiny",
    net="grid",
    net_args=("--grid.number", "3", "--grid.length", "80"),
    demand=Demand(car=1.5, truck=None, bus=None, bicycle=6.0, pedestrian=1.5),
    static=StaticConfig(lamp_spacing=20.0),
    equipped=3,
    warmup=15.0,
    route_radius=(20.0, 80.0),
)
