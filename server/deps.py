"""Annotated dependencies that keep route signatures short."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request

from server.maps import LiveMap, MapRegistry
from server.settings import Settings


async def _registry(request: Request) -> MapRegistry:
    registry: MapRegistry = request.app.state.registry
    return registry


async def _settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


RegistryDep = Annotated[MapRegistry, Depends(_registry)]
SettingsDep = Annotated[Settings, Depends(_settings)]

MapName = Annotated[str, Path(description="the map's name", max_length=64)]
TrajectoryId = Annotated[int, Path(ge=0, le=2**31, description="trajectory id within the map")]


async def _live_map(map_name: MapName, registry: RegistryDep) -> LiveMap:
    return registry.get(map_name)


MapDep = Annotated[LiveMap, Depends(_live_map)]
