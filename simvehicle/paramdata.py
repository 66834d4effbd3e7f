"""The real autopilots' parameter tables: kept here for the recorders and tests; the module lives in
`simvehicle.autopilot.paramdata` (the autopilot's live table is built from it)."""

from simvehicle.autopilot.paramdata import (
    TABLE_FILES,
    ParamDataError,
    ParamRecord,
    ParamTable,
    WireType,
    load_table,
    parse_table,
)

__all__ = ["TABLE_FILES", "ParamDataError", "ParamRecord", "ParamTable", "WireType", "load_table", "parse_table"]
