"""Maps: generate or upload, and read."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Response, status
from sqlalchemy import select

from ..db.models import MapRow
from ..errors import Invalid
from ..jobs.retention import delete_map
from ..jobs.service import get_map, world_of
from ..learning.mapgen import GenerationError, generate_map
from ..learning.minigrid_maps import MiniGridUnavailable, minigrid_map
from ..learning.world import NO_LABEL, PAPER, GridMap, World
from ..learning.worlds import WorldError
from .auth import AdminDep, MapReaderDep
from .deps import DbDep, IdPath
from .schemas import ERRORS, MapCreate, MapOut

router = APIRouter(prefix="/api/maps", tags=["maps"], responses=ERRORS)


def map_out(m: MapRow) -> MapOut:
    gm = world_of(m)
    w = gm.world
    return MapOut(id=m.id, height=m.height, width=m.width, grid=gm.to_lists(),
                  labels=gm.labels_lists(), objects=list(w.object_names),
                  regions=[f"R{k} {n}" for k, n in enumerate(w.region_names)], slip=m.slip,
                  seed=m.seed, world={**w.to_json(), "fingerprint": w.fingerprint})


def _world(body: MapCreate) -> World:
    try:
        return World.from_json(body.world)
    except WorldError as exc:
        raise Invalid(f"world: {exc}") from None


def _labels(body: MapCreate) -> np.ndarray | None:
    if body.labels is None:
        return None
    rows = body.labels
    if any(len(r) != len(rows[0]) for r in rows):
        raise Invalid("'labels' rows must all have the same length")
    return np.asarray([[NO_LABEL if k is None else k for k in r] for r in rows], dtype=np.int64)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=MapOut,
             summary="Generate a map from a seed, or upload a grid")
def create_map(body: MapCreate, who: AdminDep, db: DbDep) -> MapOut:
    kind = _world(body)
    labels = _labels(body)
    try:
        if body.minigrid is not None:
            mg = body.minigrid
            world = minigrid_map(mg.env_id, mg.seed, mg.regions_by, slip=body.slip)
            kind, seed = world.world, None
        elif body.generate is not None:
            g = body.generate
            world = generate_map(g.height, g.width, g.seed, slip=body.slip, world=kind)
            seed = g.seed
        else:
            world = GridMap(np.asarray(body.grid, dtype=np.int64), slip=body.slip, world=kind)
            seed = None
        if labels is not None:
            world = GridMap(world.grid, slip=body.slip, world=kind, given_labels=labels)
    except (ValueError, GenerationError, MiniGridUnavailable) as exc:
        raise Invalid(str(exc)) from None
    stored_world = None if kind.to_json() == PAPER.to_json() else kind.to_json()
    with db.session() as s:
        row = MapRow(height=world.height, width=world.width, grid=world.to_lists(),
                     slip=body.slip, seed=seed, world=stored_world,
                     labels=None if labels is None else world.labels_lists())
        s.add(row)
        s.flush()
        return map_out(row)


@router.get("", response_model=list[MapOut], summary="All maps")
def list_maps(who: AdminDep, db: DbDep) -> list[MapOut]:
    with db.session() as s:
        return [map_out(m) for m in s.scalars(select(MapRow).order_by(MapRow.created_at))]


@router.get("/{map_id}", response_model=MapOut, summary="One map with its region labels")
def read_map(map_id: IdPath, who: MapReaderDep, db: DbDep) -> MapOut:
    with db.session() as s:
        return map_out(get_map(s, map_id))


@router.delete("/{map_id}", status_code=status.HTTP_204_NO_CONTENT,
               summary="Delete a map no job uses")
def remove_map(map_id: IdPath, who: AdminDep, db: DbDep) -> Response:
    delete_map(db, map_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
