"""The architecture's rules, checked: stages talk through declared names only, no stage
module imports another, every declared name exists, each field has one owner."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from twin.errors import InputError
from twin.plan import check_declarations, merge_fragment, order_stages, providers
from twin.products import PRODUCTS
from twin.stage import Context, FrameInput, Stage
from twin.stages import STAGES

STAGE_DIR = Path(__file__).resolve().parents[1] / "stages"


def _stage_modules() -> dict[str, str]:
    """module name -> stage name, for the modules of stages/ that hold a stage"""
    return {cls.__module__.rsplit(".", 1)[1]: name for name, cls in STAGES.items()}


def test_module_names_match_stage_names():
    for module, stage in _stage_modules().items():
        assert module == stage, f"stage '{stage}' lives in stages/{module}.py"


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:  # relative: stages/.mod
                out.add(mod.split(".")[0] if mod else "")
                out |= {a.name for a in node.names} if not mod else set()
            elif mod.startswith("twin.stages."):
                out.add(mod.split(".")[2])
        elif isinstance(node, ast.Import):
            out |= {a.name.split(".")[2] for a in node.names if a.name.startswith("twin.stages.")}
    return out


@pytest.mark.parametrize("module", sorted(_stage_modules()))
def test_no_stage_module_imports_another(module):
    stage_modules = set(_stage_modules())
    bad = (_imports(STAGE_DIR / f"{module}.py") & stage_modules) - {module}
    assert not bad, f"stages/{module}.py imports stage module(s) {sorted(bad)}: shared code belongs in twin/ or a helper"


def test_core_imports_no_stage_internals():
    root = STAGE_DIR.parent / "twin"
    for path in root.rglob("*.py"):
        if path.parts[-2] == "eval" or path.name == "cli.py":
            continue  # evaluations and the CLI run stages through their public classes
        assert not (_imports(path) & set(_stage_modules())), f"{path} imports a stage module"


def test_declarations_are_known_and_single_owned():
    for cls in STAGES.values():
        check_declarations(cls)
    owners = providers([cls() for cls in STAGES.values() if cls.name != "detect"] + [STAGES["detect"]()])
    assert set(PRODUCTS) <= set(owners), "every product has a provider"
    order = [s.name for s in order_stages([cls() for cls in STAGES.values()])]
    for cls in STAGES.values():  # each stage after the owners of what it reads
        for name in (*cls.consumes, *cls.uses, *cls.refines):
            if name in owners and owners[name].name != cls.name:
                assert order.index(owners[name].name) < order.index(cls.name), (cls.name, name)


class _Maker(Stage):
    name = "maker"
    provides = ("objects", "objects.cls", "objects.score")

    def process(self, ctx):
        return {"objects": [{"key": 0, "cls": "car", "score": 0.9}]}


class _Sneaky(Stage):
    name = "sneaky"
    provides = ("objects.brake",)

    def process(self, ctx):
        return {"objects": [{"key": 0, "brake": "on", "score": 0.1}]}


def test_fragment_with_undeclared_field_is_refused():
    scene: dict = {}
    merge_fragment(scene, _Maker(), _Maker().process(None))
    with pytest.raises(ValueError, match=r"objects\.score, which it does not declare"):
        merge_fragment(scene, _Sneaky(), _Sneaky().process(None))


def test_two_owners_of_one_field_are_refused():
    class Other(_Sneaky):
        name = "other"

    with pytest.raises(InputError, match="provided by both stage 'sneaky' and stage 'other'"):
        providers([_Sneaky(), Other()])


def test_missing_product_names_both_stages(tmp_path):
    from twin.stage import MissingProduct

    ctx = Context(FrameInput(3, 0.3, None), stage="motion", providers={"lifted": "lift"})
    with pytest.raises(MissingProduct, match="stage 'motion' needs product 'lifted', but stage 'lift' provided none on frame 3"):
        ctx.product("lifted", required=True)
    assert ctx.product("flow") is None


def test_consumed_name_without_provider_is_an_input_error():
    class Needy(Stage):
        name = "needy"
        consumes = ("flow",)

    with pytest.raises(InputError, match="stage 'needy' consumes 'flow', which no selected stage provides"):
        order_stages([Needy()])
