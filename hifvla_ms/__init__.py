"""hifvla-ms: ManiSkill3 evaluation and data-collection harness for motion-aware VLA policies."""

__version__ = "0.1.0"
