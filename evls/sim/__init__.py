"""The simulated tank: scene, trajectory, renderer, serial and sonar generators, emulators."""
