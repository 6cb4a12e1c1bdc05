"""D'Claw scenes and tasks as pure functions, the JAX renderer, goal examples."""
