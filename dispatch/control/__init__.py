"""The distributed rule: communication graphs, the rule, the closed loop, its stability."""
