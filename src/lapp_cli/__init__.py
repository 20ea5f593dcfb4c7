"""lapp: teach legged robots behaviours from language (LLM-assisted preference prediction)."""

__version__ = "0.1.0"
