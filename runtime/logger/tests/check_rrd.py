"""Reads a valhil .rrd with rerun-sdk and prints, as one JSON document, the rows per entity
(chunk rows summed) and, for the entities named on the command line, the rows a dataframe
query on the `time` timeline returns.

    python check_rrd.py RUN.rrd vehicle/truth/position_m/z vehicle/state/position_m/x ...
"""

import json
import sys

from rerun.experimental import RrdReader


def main() -> None:
    path, wanted = sys.argv[1], sys.argv[2:]
    store = RrdReader(path).stream().collect()
    rows: dict[str, int] = {}
    static: list[str] = []
    for chunk in store.stream():
        name = chunk.entity_path.lstrip("/")
        rows[name] = rows.get(name, 0) + chunk.num_rows
        if chunk.is_static and name not in static:
            static.append(name)
    queried: dict[str, int] = {}
    for entity in wanted:
        df = store.reader(index="time", contents="/" + entity)
        queried[entity] = int(df.count())
    print(json.dumps({"rows": rows, "static": static, "queried": queried}))


if __name__ == "__main__":
    main()
