"""List (and optionally rebuild) exactly the stale asset partitions, using Dagster's own
stale-status resolver (code versions and input data versions), which the CLI does not expose.

    python -m assets.stale                # list stale asset partitions and why
    python -m assets.stale --materialize  # re-materialise them, in dependency order

Uses $DAGSTER_HOME's instance (what `dagster dev` and `make run` use).
"""

import argparse
import re
import sys

from dagster import AssetKey, DagsterInstance, Definitions
from dagster._core.asset_graph_view.asset_graph_view import AssetGraphView, TemporalContext
from dagster._core.definitions.data_version import CachingStaleStatusResolver, StaleStatus
from dagster._time import get_current_datetime

from resources.artifacts import RECORDINGS  # every recording feeds the episodes of a task that reads them


def _resolver(defs: Definitions, instance: DagsterInstance) -> CachingStaleStatusResolver:
    graph = defs.resolve_asset_graph()
    view = AssetGraphView(
        temporal_context=TemporalContext(effective_dt=get_current_datetime(),
                                         last_event_id=instance.event_log_storage.get_maximum_record_id()),
        instance=instance,
        asset_graph=graph,
    )
    return CachingStaleStatusResolver(instance, graph, loading_context=view)


def needs_materialisation(defs: Definitions, instance: DagsterInstance, keys, partition: str | None) -> list[AssetKey]:
    """The keys (in the given order) that are missing or stale for ``partition``, or downstream of one
    that is (it will change them once rebuilt)."""
    resolver = _resolver(defs, instance)
    graph = defs.resolve_asset_graph()
    out: list[AssetKey] = []
    for key in keys:
        status = resolver.get_status(key, partition)
        if status != StaleStatus.FRESH or any(p in out for p in graph.get(key).parent_keys):
            out.append(key)
    return out


def _related(parent: str | None, child: str | None) -> bool:
    """Whether a parent partition feeds a child partition: either is unpartitioned, or the keys of one are
    all keys of the other (task "lift" feeds predictor "lift|mix", which feeds evaluation "lift|mix@b0" but not
    "lift|real@b0")."""
    if parent is None or child is None:
        return True
    p, c = set(re.split(r"[|@]", parent)), set(re.split(r"[|@]", child))
    return p <= c or c <= p


def stale_partitions(defs: Definitions, instance: DagsterInstance) -> list[tuple[AssetKey, str | None, list[str]]]:
    """(asset key, partition, causes) for every stale asset partition, in topological order.

    Dagster's resolver flags an asset whose own code version or inputs changed; its downstream
    assets only turn stale once it is re-materialised (and then only if its data version changed).
    For "what must rebuild" we also list those downstream partitions, with the cause named.
    Never-materialised partitions count as missing, not stale.
    """
    graph = defs.resolve_asset_graph()
    resolver = _resolver(defs, instance)
    stale: dict[tuple[AssetKey, str | None], list[str]] = {}
    for key in graph.toposorted_asset_keys:
        node = graph.get(key)
        # dynamic partitions (imported recordings) are listed from the instance
        partitions = node.partitions_def.get_partition_keys(dynamic_partitions_store=instance) \
            if node.partitions_def else [None]
        for partition in partitions:
            # same partition, or any partition of a partitioned parent for an unpartitioned child,
            # or the single partition of an unpartitioned parent
            upstream = [f"upstream {pk.to_user_string()}[{pp}] is stale" for (pk, pp) in stale
                        if pk in node.parent_keys and (_related(pp, partition) or pk.to_user_string() == RECORDINGS)]
            status = resolver.get_status(key, partition)
            if status == StaleStatus.STALE:
                root_causes = resolver.get_stale_root_causes(key, partition)
                causes = [f"{c.category.name.lower()}: {c.reason}" for c in root_causes]
                stale[(key, partition)] = causes + upstream
            elif upstream and status != StaleStatus.MISSING:
                stale[(key, partition)] = upstream
    return [(key, partition, causes) for (key, partition), causes in stale.items()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m assets.stale", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--materialize", action="store_true", help="re-materialise the stale partitions")
    args = parser.parse_args(argv)
    from assets.definitions import defs

    instance = DagsterInstance.get()
    stale = stale_partitions(defs, instance)
    if not stale:
        print("nothing is stale")
        return 0
    for key, partition, causes in stale:
        print(f"STALE {key.to_user_string()}[{partition}]: {'; '.join(causes)}")
    if args.materialize:
        return 0 if rebuild(defs, instance, stale) else 1
    return 0


def rebuild(defs: Definitions, instance: DagsterInstance, stale: list[tuple[AssetKey, str | None, list[str]]]) -> bool:
    """Re-materialise stale partitions in topological order, one run per consecutive same-partition
    group (a run has one partition key; unpartitioned assets run without one). Runs a killed launch left
    holding pool slots are released first, as in `make run`."""
    from assets.main import launcher_tags, release_abandoned_runs

    release_abandoned_runs(instance)
    groups: list[tuple[str | None, set[AssetKey]]] = []
    for key, partition, _ in stale:
        if groups and groups[-1][0] == partition:
            groups[-1][1].add(key)
        else:
            groups.append((partition, {key}))
    for partition, keys in groups:
        print(f"materialising {sorted(k.to_user_string() for k in keys)} for partition {partition}")
        job = defs.resolve_implicit_job_def_def_for_assets(keys)
        result = job.get_subset(asset_selection=keys).execute_in_process(instance=instance, partition_key=partition,
                                                                          tags=launcher_tags())
        if not result.success:
            return False
    return True


if __name__ == "__main__":
    sys.exit(main())
