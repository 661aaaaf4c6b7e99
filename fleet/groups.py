"""Groups: which vehicles an operator sees.

Operators and vehicles belong to groups (`gyrogate fleet group add G --operator NAME
--vehicle ID`, or `--group G` of add-operator and add-vehicle); an operator sees, in the query
API, the stream, the live page and a vehicle's page, the vehicles that share a group with
him. An admin sees every vehicle. A fleet that uses no groups at all (no operator and no
vehicle in any group, as before groups existed) is one group: every operator sees every
vehicle. Once any group exists, an operator in no group sees none.

A vehicle of another group is answered as one that does not exist (404), so an operator
cannot learn which ids are in use elsewhere.
"""

from __future__ import annotations

from collections.abc import Iterable

from sqlalchemy import delete, exists, select, union_all

from gyrogate.fleet.db import FleetDB, operator_groups, operators, vehicle_groups, vehicles
from gyrogate.fleet.operators import Operator
from gyrogate.vehicle_id import vehicle_id_problem


class UnknownMember(ValueError):
    """A group change naming an operator or a vehicle that does not exist."""


def check_group_name(group: str) -> None:
    problem = vehicle_id_problem(group)  # printable, short, no separators
    if problem is not None:
        raise ValueError(problem.replace("vehicle id", "group name"))


def add_members(
    db: FleetDB, group: str, *, operators_: Iterable[str] = (), vehicles_: Iterable[str] = ()
) -> None:
    """Put operators and vehicles (which must exist) into `group`; members stay members."""
    check_group_name(group)
    ops, vids = sorted(set(operators_)), sorted(set(vehicles_))
    with db.engine.connect() as conn:
        known_ops = {
            r.name for r in conn.execute(select(operators.c.name).where(operators.c.name.in_(ops)))
        }
        known_vids = {
            r.id for r in conn.execute(select(vehicles.c.id).where(vehicles.c.id.in_(vids)))
        }
    missing = [f"operator {o}" for o in ops if o not in known_ops]
    missing += [f"vehicle {v}" for v in vids if v not in known_vids]
    if missing:
        raise UnknownMember("no " + ", no ".join(missing))
    with db._writer.begin() as conn:
        if ops:
            stmt = db._insert(operator_groups).on_conflict_do_nothing()
            conn.execute(stmt, [{"operator": o, "grp": group} for o in ops])
        if vids:
            stmt = db._insert(vehicle_groups).on_conflict_do_nothing()
            conn.execute(stmt, [{"vehicle": v, "grp": group} for v in vids])


def remove_members(
    db: FleetDB, group: str, *, operators_: Iterable[str] = (), vehicles_: Iterable[str] = ()
) -> None:
    with db._writer.begin() as conn:
        ops, vids = sorted(set(operators_)), sorted(set(vehicles_))
        if ops:
            conn.execute(
                delete(operator_groups)
                .where(operator_groups.c.grp == group)
                .where(operator_groups.c.operator.in_(ops))
            )
        if vids:
            conn.execute(
                delete(vehicle_groups)
                .where(vehicle_groups.c.grp == group)
                .where(vehicle_groups.c.vehicle.in_(vids))
            )


def list_groups(db: FleetDB) -> dict[str, dict[str, list[str]]]:
    """{group: {"operators": [...], "vehicles": [...]}}."""
    out: dict[str, dict[str, list[str]]] = {}
    with db.engine.connect() as conn:
        for op, grp in conn.execute(select(operator_groups.c.operator, operator_groups.c.grp)):
            out.setdefault(grp, {"operators": [], "vehicles": []})["operators"].append(op)
        for vid, grp in conn.execute(select(vehicle_groups.c.vehicle, vehicle_groups.c.grp)):
            out.setdefault(grp, {"operators": [], "vehicles": []})["vehicles"].append(vid)
    return {g: {k: sorted(v) for k, v in m.items()} for g, m in sorted(out.items())}


def visible_vehicles(db: FleetDB, operator: Operator) -> frozenset[str] | None:
    """The vehicles `operator` may see; None: every vehicle (an admin, or no groups in use)."""
    if operator.admin:
        return None
    in_use = select(exists(union_all(select(operator_groups.c.grp), select(vehicle_groups.c.grp))))
    mine = select(operator_groups.c.grp).where(operator_groups.c.operator == operator.name)
    q = select(vehicle_groups.c.vehicle).where(vehicle_groups.c.grp.in_(mine)).distinct()
    with db.engine.connect() as conn:
        if not conn.execute(in_use).scalar():
            return None
        return frozenset(r.vehicle for r in conn.execute(q))
