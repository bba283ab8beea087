"""The one reader of TensorBoard scalars that the benchmark tools and the tests share.

from tb import events, scalars        # in a tool run as `python benchmark/TOOL.py`
scalars("runs/CartPole-v1__dqn__1__1797400000")["charts/episodic_return"]   # [(step, value), ...]
"""

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def events(run_dir: str, keep: int = 0) -> dict:
    """Every scalar tag of a run (a directory of event files) and its events (.wall_time, .step, .value) in the
    order they were written; keep=N reads the last N of each tag only (0: all of them)."""
    reader = EventAccumulator(run_dir, size_guidance={"scalars": keep})
    reader.Reload()
    return {tag: reader.Scalars(tag) for tag in reader.Tags()["scalars"]}


def scalars(run_dir: str) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag of a run as (step, value) pairs."""
    return {tag: [(e.step, e.value) for e in tag_events] for tag, tag_events in events(run_dir).items()}


def values(run_dir: str, tag: str) -> list[float]:
    """One tag's values in order; none if the run never logged it."""
    return [e.value for e in events(run_dir).get(tag, [])]
