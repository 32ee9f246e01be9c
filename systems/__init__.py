"""LeafSystems of the controller and of the simulated world, one paper block a module."""
