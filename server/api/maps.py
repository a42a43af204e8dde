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
from ..learning.world import OBJECTS, REGION_NAMES, GridMap
from .auth import AdminDep, MapReaderDep
from .deps import DbDep, IdPath
from .schemas import ERRORS, MapCreate, MapOut

router = APIRouter(prefix="/api/maps", tags=["maps"], responses=ERRORS)


def map_out(m: MapRow) -> MapOut:
    world = world_of(m)
    return MapOut(id=m.id, height=m.height, width=m.width, grid=world.to_lists(),
                  labels=world.labels_lists(), objects=list(OBJECTS),
                  regions=[f"R{k} {n}" for k, n in enumerate(REGION_NAMES)], slip=m.slip,
                  seed=m.seed)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=MapOut,
             summary="Generate a map from a seed, or upload a grid")
def create_map(body: MapCreate, who: AdminDep, db: DbDep) -> MapOut:
    if body.generate is not None:
        g = body.generate
        try:
            world = generate_map(g.height, g.width, g.seed, slip=body.slip)
        except (ValueError, GenerationError) as exc:
            raise Invalid(str(exc)) from None
        seed = g.seed
    else:
        world = GridMap(np.asarray(body.grid, dtype=np.int64), slip=body.slip)
        seed = None
    with db.session() as s:
        row = MapRow(height=world.height, width=world.width, grid=world.to_lists(),
                     slip=body.slip, seed=seed)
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
