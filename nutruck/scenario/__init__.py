"""Scenarios: the schema, the readers, the nuPlan writer, batching and ego re-assignment."""

from .schema import (  # noqa: F401
    DT,
    HISTORY_STEPS,
    SIM_STEPS,
    Area,
    EgoTrack,
    Lane,
    LaneType,
    MapData,
    Metadata,
    ObjectType,
    Route,
    Scenario,
    ScenarioError,
    StopLine,
    Tracks,
    TrafficLights,
    TrafficLightState,
    validate,
)
