"""The agents that act in an episode, one per mode: `planner` (agents.planner), `learned`
(agents.learned), `verified` (agents.verified), `dagger` (agents.dagger); `agents.modes`
registers them."""
