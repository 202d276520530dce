"""Reading what users bring: shipped data, scenario files, standard grid cases."""
