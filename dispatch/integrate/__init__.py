"""Integrators of the closed loop, behind one signature (see :data:`METHODS`)."""
