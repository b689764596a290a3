"""Planning: IK, trajectory optimisation, geometric planning, motion generation."""
