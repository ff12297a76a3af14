"""The collection pipeline (`collect(CollectConfig)`), run by `python -m hifvla_ms.collect`, the demo,
the tests and the benchmarks; see `hifvla_ms.collection.pipeline`."""

from hifvla_ms.collection.pipeline import CollectConfig, collect, collect_task, format_summary, short_tasks

__all__ = ["CollectConfig", "collect", "collect_task", "format_summary", "short_tasks"]
