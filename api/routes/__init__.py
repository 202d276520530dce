"""One router per resource: health, scenarios, equilibrium, simulations."""

from . import equilibrium, health, scenarios, simulations

__all__ = ["equilibrium", "health", "scenarios", "simulations"]
