"""Reads a valhil .rrd with rerun-sdk and prints, as one JSON document, the rows per entity
(chunk rows summed), the static entities, and for the entities named on the command line the
rows they hold on the `time` timeline.

    python check_rrd.py RUN.rrd vehicle/truth/position_m/z vehicle/state/position_m/x ...

(Chunk-level: rerun-sdk's dataframe reader needs the optional `datafusion` package.)
"""

import json
import sys

from rerun.experimental import RrdReader


def main() -> None:
    path, wanted = sys.argv[1], sys.argv[2:]
    rows: dict[str, int] = {}
    static: list[str] = []
    timed: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        name = chunk.entity_path.lstrip("/")
        rows[name] = rows.get(name, 0) + chunk.num_rows
        if chunk.is_static:
            if name not in static:
                static.append(name)
        elif "time" in chunk.timeline_names:
            timed[name] = timed.get(name, 0) + chunk.num_rows
    queried = {entity: timed.get(entity, 0) for entity in wanted}
    print(json.dumps({"rows": rows, "static": static, "queried": queried}))


if __name__ == "__main__":
    main()
