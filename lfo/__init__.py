"""lfo: one-shot learning of multi-step tasks from observation."""
__version__ = "0.1.0"
