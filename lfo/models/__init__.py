"""LightningModules (the systems: losses, steps, logging); their networks live in ``components``."""
