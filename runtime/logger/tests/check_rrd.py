"""Reads a valhil .rrd with rerun-sdk (0.36.3) and prints, as one JSON document:

- "rows": rows per entity (chunk rows summed, every timeline and static);
- "static": the entities with static data;
- "queried": for each entity named on the command line, the rows it holds on the index
  timeline, read through rerun-sdk's dataframe reader (DataFusion: rerun-sdk[datafusion]);
- "range": for those entities, the smallest and largest scalar, and the last one (null for a NaN);
- "texts": for each entity named with --texts, its TextLog texts in index order.

    python check_rrd.py [--index TIMELINE] [--texts ENTITY] RUN.rrd vehicle/truth/position_m/z ...

The index timeline is `time` (valhil run recordings) unless --index names another
(`sim_time` for experiment recordings).
"""

import json
import sys

import pyarrow.compute as pc
from rerun.experimental import RrdReader


def main() -> None:
    args = sys.argv[1:]
    index = "time"
    text_entities: list[str] = []
    while args[:1] in (["--index"], ["--texts"]):
        if args[0] == "--index":
            index = args[1]
        else:
            text_entities.append(args[1])
        args = args[2:]
    path, wanted = args[0], args[1:]

    rows: dict[str, int] = {}
    static: list[str] = []
    chunks = []
    for chunk in RrdReader(path).stream():
        chunks.append(chunk)
        name = chunk.entity_path.lstrip("/")
        rows[name] = rows.get(name, 0) + chunk.num_rows
        if chunk.is_static and name not in static:
            static.append(name)

    queried: dict[str, int] = {}
    ranges: dict[str, list[float]] = {}
    texts: dict[str, list[str]] = {}
    if wanted or text_entities:
        from rerun.experimental import ChunkStore

        store = ChunkStore.from_chunks(chunks)
        for entity in text_entities:
            table = store.reader(index=index, contents=["/" + entity]).to_arrow_table()
            column = f"/{entity}:TextLog:text"
            texts[entity] = (
                [t for t in pc.list_flatten(table.column(column).drop_null()).to_pylist()]
                if column in table.column_names
                else []
            )
        for entity in wanted:
            table = store.reader(index=index, contents=["/" + entity]).to_arrow_table()
            column = f"/{entity}:Scalars:scalars"
            if column not in table.column_names:
                queried[entity] = 0
                continue
            values = pc.list_flatten(table.column(column).drop_null())
            queried[entity] = len(table.column(column).drop_null())
            if len(values) > 0:
                ranges[entity] = [
                    pc.min(values).as_py(),
                    pc.max(values).as_py(),
                    values[len(values) - 1].as_py(),
                ]
    # A NaN (a figure not known yet, as `sensor_to_esc_us` before the first ESC command) is
    # not JSON: it is printed as null.
    for entity, r in ranges.items():
        ranges[entity] = [None if v is None or v != v else v for v in r]
    print(json.dumps({"rows": rows, "static": static, "queried": queried, "range": ranges,
                      "texts": texts}))


if __name__ == "__main__":
    main()
