"""The units: the generator table, plant families and their multi-integrator wrapping."""
