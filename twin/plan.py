"""The stage plan: which stage owns which name, the order the stages run in, and the
check that a fragment holds only what its stage declared (:mod:`twin.stage`)."""

from __future__ import annotations

from .errors import InputError
from .products import PRODUCTS
from .schema import Frame, Object, Sign, TrafficLight
from .stage import COLLECTIONS, Stage

#: the fields of each keyed collection's rows
ROW_FIELDS = {"objects": set(Object.model_fields), "traffic_lights": set(TrafficLight.model_fields),
              "signs": set(Sign.model_fields)}
#: top-level scene fields a stage may provide (the rest is the source's and the runner's)
STAGE_FIELDS = set(Frame.model_fields) - {"schema_version", "index", "timestamp", "image", "camera", "debug",
                                           "files", "stages"}


def known(name: str) -> bool:
    """Whether ``name`` is a product, a stage-writable scene field or a collection's field."""
    coll, dot, fld = name.partition(".")
    if dot:
        return coll in ROW_FIELDS and fld in ROW_FIELDS[coll]
    return name in PRODUCTS or name in STAGE_FIELDS


def check_declarations(cls: type[Stage]) -> None:
    """Every name a stage class declares is a product or a scene field; it neither
    provides and refines the same name nor consumes what it provides."""
    for kind in ("provides", "refines", "consumes", "uses"):
        for name in getattr(cls, kind):
            if not known(name):
                raise ValueError(f"stage '{cls.name}' {kind} '{name}', which is neither a product of "
                                 "twin.products nor a scene field")
    both = set(cls.provides) & (set(cls.refines) | set(cls.consumes) | set(cls.uses))
    if both:
        raise ValueError(f"stage '{cls.name}' provides and also refines or consumes {sorted(both)}")


def providers(stages: list[Stage]) -> dict[str, Stage]:
    """Name -> the one selected stage that provides it."""
    out: dict[str, Stage] = {}
    for s in stages:
        for name in s.provides:
            if name in out:
                raise InputError(f"'{name}' is provided by both stage '{out[name].name}' and stage '{s.name}'")
            out[name] = s
    return out


def order_stages(stages: list[Stage]) -> list[Stage]:
    """Stages sorted so each runs after the providers and refiners of what it reads, and
    refiners after the owner of what they refine (stable for independent ones)."""
    for s in stages:
        check_declarations(type(s))
    prov = providers(stages)
    refiners: dict[str, list[Stage]] = {}
    for s in stages:
        for name in s.refines:
            refiners.setdefault(name, []).append(s)
    deps: dict[str, set[str]] = {s.name: set() for s in stages}
    for s in stages:
        reads = set(s.consumes) | set(s.uses)
        for name in reads | set(s.refines):
            coll = name.partition(".")[0]
            for owner_name in {name, coll}:
                p = prov.get(owner_name)
                if p is not None and p is not s:
                    deps[s.name].add(p.name)
            if name in s.consumes and name not in prov:
                raise InputError(f"stage '{s.name}' consumes '{name}', which no selected stage provides")
        for name in reads - set(s.refines):
            deps[s.name] |= {r.name for r in refiners.get(name, []) if r is not s}
    by_name = {s.name: s for s in stages}
    done: list[Stage] = []
    visiting: set[str] = set()

    def visit(s: Stage) -> None:
        if s in done:
            return
        if s.name in visiting:
            raise InputError(f"stage dependency cycle through '{s.name}'")
        visiting.add(s.name)
        for d in sorted(deps[s.name], key=lambda n: stages.index(by_name[n])):
            visit(by_name[d])
        visiting.discard(s.name)
        done.append(s)

    for s in stages:
        visit(s)
    ancestors: dict[str, set[str]] = {}
    for s in done:
        ancestors[s.name] = set(deps[s.name]).union(*(ancestors[d] for d in deps[s.name]))
    for name, rs in refiners.items():
        chain = sorted(rs, key=done.index)
        for a, b in zip(chain, chain[1:]):
            if a.name not in ancestors[b.name]:
                raise InputError(f"stages '{a.name}' and '{b.name}' both refine '{name}' but nothing they "
                                 "read orders them")
    return done


def merge_fragment(scene: dict, stage: Stage, frag: dict) -> None:
    """Put a stage's fragment into the scene merged so far (collections as lists of rows
    indexed by key), refusing what the stage did not declare."""
    allowed = set(stage.provides) | set(stage.refines)
    for key, value in frag.items():
        if key in ("debug", "files"):
            scene.setdefault(key, {}).update(value)
        elif key in COLLECTIONS:
            creates = key in stage.provides
            rows = scene.get(key) or []
            if creates and not rows:
                if [r.get("key") for r in value] != list(range(len(value))):
                    raise ValueError(f"stage '{stage.name}' created '{key}' rows without keys 0..N-1")
                rows = [{"key": i} for i in range(len(value))]
            for r in value:
                k = r.get("key")
                if not isinstance(k, int) or not 0 <= k < len(rows):
                    raise ValueError(f"stage '{stage.name}' wrote '{key}' row {k!r}, which does not exist")
                bad = sorted(f"{key}.{f}" for f in r if f != "key" and f"{key}.{f}" not in allowed)
                if bad:
                    raise ValueError(f"stage '{stage.name}' wrote {', '.join(bad)}, which it does not declare")
                rows[k] = rows[k] | r
            scene[key] = rows
        elif key in allowed:
            scene[key] = value
        else:
            raise ValueError(f"stage '{stage.name}' wrote '{key}', which it does not declare")


def scene_document(scene: dict) -> dict:
    """The merged scene as the frame document: rows without their keys, in key order."""
    doc = dict(scene)
    for name in COLLECTIONS:
        if name in doc:
            doc[name] = [{k: v for k, v in r.items() if k != "key"} for r in doc[name]]
    for name in ("debug", "files"):
        doc[name] = dict(sorted(doc.get(name, {}).items()))
    return doc
