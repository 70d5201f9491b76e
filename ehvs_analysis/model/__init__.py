"""The servo model: plant parameters (`PlantParams`), the plant's equations and equilibrium,
and the paper's scenarios (`SCENARIOS`)."""
