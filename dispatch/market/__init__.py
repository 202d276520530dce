"""The market: Cournot price and costs, constraints, the game and its exact equilibrium."""
