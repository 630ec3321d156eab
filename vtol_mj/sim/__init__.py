"""MuJoCo as the plant: scenario, scene, plant, the physics-rate loop, metrics and the run."""
