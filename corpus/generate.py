"""Write taskkb's bundled corpus: the paper's kind of behavior trees, in BehaviorTree.CPP v4 XML.

Run ``python corpus/generate.py`` (or ``python corpus/generate.py OUT_DIR``) to (re)write every
XML file, ``manifest.json`` included. The output is deterministic: the same script writes the
same bytes.

What is here (Cao & Lee, Section IV-A and Table II):

* :data:`STRUCTURES`: 10 tree structures of Sequence and Action nodes only, 2-4 layers, 3-9
  actions, fan-out 2-6. A structure is a nested list; ``A`` marks an action slot, a list is a
  ``Sequence`` over its items.
* :data:`TASKS`: for each split ("train": the paper's 30 trees; "test": the 30 new trees whose
  Action nodes all differ from the first 30) and each category (welding, cooking, packaging),
  10 tasks: task k fills structure k with its actions, left to right in execution order.
* Primitive tasks (Action IDs, CamelCase, every word in GloVe 6B's vocabulary) follow the
  paper's sources: welding from ISO 2553 weld symbols / ISO 4063 processes plus the robot steps
  around them; cooking from atomic manipulation actions on kitchen objects (Aein et al.'s
  library of manipulation actions: pick, place, put, take, cut, chop, slice, stir, pour, fill,
  grasp, push, scoop, cover, uncover, break...); packaging from industrial packaging automation
  (ABB's report: pick and place, packing, case erecting, labelling, wrapping, palletizing).
* :data:`FIG8` (extra): trees over the same four actions in different structures (flat,
  nested, deep, reversed halves, T1->T1 and T1->T1->T1 repetition), for Fig. 8 / Eq. (5).
* :data:`TRANSFER` (extra): Fig. 10's case study. A source tree and a target tree that differ
  only in the sub-tree at path ``1/0``; that sub-tree has 1 sibling in its parent and its
  parent 2 siblings at the top, so under plain averaging it enters the root embedding divided
  by 2 * 3 = 6. Both sub-trees are also written as stand-alone trees.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

A = "A"
"""An action slot in a structure."""

Structure = list[Any]

STRUCTURES: dict[int, Structure] = {
    1: [A, A, A],  # 2 layers, 3 actions
    2: [A, [A, A], A],  # 3 layers, 4 actions (the paper's Fig. 3 shape)
    3: [[A, A], [A, A, A]],  # 3 layers, 5 actions
    4: [A, [A, [A, A]], A],  # 4 layers, 5 actions
    5: [A, A, A, A, A, A],  # 2 layers, 6 actions
    6: [[A, A, A], A, [A, A, A]],  # 3 layers, 7 actions
    7: [A, [A, A, [A, A]], [A, A]],  # 4 layers, 7 actions
    8: [[A, A], [A, A], [A, A], [A, A]],  # 3 layers, 8 actions
    9: [A, [[A, A], [A, A, A]], A, A],  # 4 layers, 8 actions
    10: [A, A, [A, A, A, A], [A, [A, A]]],  # 4 layers, 9 actions
}

CATEGORIES = ("welding", "cooking", "packaging")
PREFIX = {"welding": "w", "cooking": "c", "packaging": "p"}

# (short name, actions in execution order). Task k of a category uses structure k.
Task = tuple[str, list[str]]

TASKS: dict[str, dict[str, list[Task]]] = {
    "train": {
        "welding": [
            ("butt_weld_plates", ["ClampWorkpiece", "ButtWeld", "InspectBead"]),
            ("fillet_weld_corner", ["PositionTorch", "IgniteArc", "FilletWeld", "InspectBead"]),
            ("plug_weld_lap_joint", [
                "ClampWorkpiece", "PreheatPlate", "PositionTorch", "PlugWeld", "CoolJoint",
            ]),
            ("spot_weld_sheets", [
                "ClampWorkpiece", "PositionElectrode", "PressElectrode", "SpotWeld",
                "ReleaseClamp",
            ]),
            ("seam_weld_tank", [
                "ScanJoint", "PositionTorch", "FeedWire", "SeamWeld", "GrindSeam", "InspectBead",
            ]),
            ("bevel_groove_pipe", [
                "ClampWorkpiece", "ScanJoint", "BevelGroove", "PreheatPlate",
                "PositionTorch", "ButtWeld", "GrindSeam",
            ]),
            ("edge_weld_flange", [
                "ClampWorkpiece", "PositionTorch", "IgniteArc", "EdgeWeld", "CoolJoint",
                "RemoveSpatter", "InspectBead",
            ]),
            ("surfacing_shaft", [
                "ClampWorkpiece", "PreheatPlate", "PositionTorch", "SurfacingWeld",
                "CoolJoint", "GrindSeam", "InspectBead", "ReleaseClamp",
            ]),
            ("fillet_and_plug_frame", [
                "ScanJoint", "PositionTorch", "FilletWeld", "CleanNozzle", "FeedWire",
                "PlugWeld", "GrindSeam", "InspectBead",
            ]),
            ("butt_weld_beam", [
                "ClampWorkpiece", "PreheatPlate", "PositionTorch", "IgniteArc", "FeedWire",
                "ButtWeld", "CoolJoint", "RemoveSpatter", "InspectBead",
            ]),
        ],
        "cooking": [
            ("slice_salmon", ["PickKnife", "SliceSalmon", "GraspPlate"]),
            ("cucumber_and_water", ["PickKnife", "CutCucumber", "GraspCup", "FillWater"]),
            ("fry_in_pan", ["GraspBottle", "PourOil", "PlacePan", "StirContainer", "GraspPlate"]),
            ("serve_soup", ["PickSpoon", "GraspBowl", "StirSoup", "PourSoup", "PlaceBowl"]),
            ("boil_onion", [
                "GraspPot", "FillWater", "PlacePot", "ChopOnion", "PourOil", "StirContainer",
            ]),
            ("plate_salmon", [
                "PickKnife", "SliceSalmon", "PlaceKnife", "GraspPlate", "PlaceSalmon",
                "CoverPlate", "PushPlate",
            ]),
            ("sweet_milk", [
                "GraspCup", "PickSpoon", "ScoopSugar", "PourMilk", "StirCup", "PlaceCup",
                "PushCup",
            ]),
            ("onion_stock", [
                "GraspPot", "FillWater", "PlacePot", "CoverPot", "PickKnife", "ChopOnion",
                "UncoverPot", "StirContainer",
            ]),
            ("scrambled_egg", [
                "GraspBowl", "BreakEgg", "StirBowl", "GraspBottle", "PourOil", "PlacePan",
                "PourBowl", "GraspPlate",
            ]),
            ("cucumber_salad", [
                "PickKnife", "CutCucumber", "SliceTomato", "ChopOnion", "PlaceKnife",
                "GraspBowl", "PourOil", "StirBowl", "GraspPlate",
            ]),
        ],
        "packaging": [
            ("label_package", ["PickPackage", "ScanBarcode", "AttachLabel"]),
            ("pack_product", ["FoldBox", "PickProduct", "PackProduct", "SealCarton"]),
            ("weigh_and_label", [
                "PickPackage", "WeighPackage", "PrintLabel", "AttachLabel", "StackBox",
            ]),
            ("palletize_boxes", [
                "PlaceBoard", "StackBox", "ArrangePallet", "WrapFilm", "StrapPallet",
            ]),
            ("pack_with_divider", [
                "FoldBox", "InsertDivider", "PickProduct", "PackProduct", "TapeCarton",
                "AttachLabel",
            ]),
            ("pack_seal_label", [
                "FoldBox", "PickProduct", "PackProduct", "SealCarton", "ScanBarcode",
                "PrintLabel", "AttachLabel",
            ]),
            ("load_pallet", [
                "PlaceBoard", "PickPackage", "StackBox", "ArrangePallet", "LoadPallet",
                "WrapFilm", "StrapPallet",
            ]),
            ("fill_carton", [
                "FoldBox", "InsertDivider", "PickProduct", "FillCarton", "SealCarton",
                "TapeCarton", "WeighPackage", "AttachLabel",
            ]),
            ("carton_packages", [
                "ScanBarcode", "PickPackage", "PlaceCarton", "FillCarton", "SealCarton",
                "PrintLabel", "AttachLabel", "StackBox",
            ]),
            ("ship_pallet", [
                "PlaceBoard", "PickPackage", "StackBox", "ArrangePallet", "LoadPallet",
                "WrapFilm", "StrapPallet", "AttachLabel", "ShipPallet",
            ]),
        ],
    },
    "test": {
        "welding": [
            ("stud_weld_bracket", ["MountFixture", "StudWeld", "ReleaseFixture"]),
            ("tack_weld_frame", ["AlignTorch", "StrikeArc", "TackWeld", "ChipSlag"]),
            ("slot_weld_cover", [
                "MountFixture", "MeasureGap", "AlignTorch", "SlotWeld", "CoolWeld",
            ]),
            ("projection_weld_nut", [
                "MountFixture", "AlignElectrode", "SqueezeSheets", "ProjectionWeld",
                "ReleaseFixture",
            ]),
            ("laser_weld_housing", [
                "MeasureGap", "AlignTorch", "PurgeArgon", "LaserWeld", "BrushSeam",
                "CheckPenetration",
            ]),
            ("square_groove_backing", [
                "MountFixture", "MeasureGap", "SquareGroove", "HeatFlange", "AlignTorch",
                "BackingWeld", "ChipSlag",
            ]),
            ("flare_groove_tube", [
                "MountFixture", "AlignTorch", "StrikeArc", "FlareGroove", "CoolWeld",
                "ChipSlag", "CheckPenetration",
            ]),
            ("flash_weld_rail", [
                "MountFixture", "HeatFlange", "AlignElectrode", "FlashWeld", "TrimBurr",
                "CoolWeld", "CheckPenetration", "ReleaseFixture",
            ]),
            ("friction_weld_solder", [
                "MeasureGap", "AlignTorch", "FrictionWeld", "TrimWire", "PurgeArgon",
                "SolderJoint", "BrushSeam", "CheckPenetration",
            ]),
            ("arc_weld_vessel", [
                "MountFixture", "HeatFlange", "AlignTorch", "StrikeArc", "TrimWire",
                "ArcWeld", "CoolWeld", "ChipSlag", "CheckPenetration",
            ]),
        ],
        "cooking": [
            ("cut_apple", ["PickFork", "CutApple", "GraspSaucer"]),
            ("brew_tea", ["GraspKettle", "FillKettle", "PlaceKettle", "PourTea"]),
            ("knead_dough", ["GraspJar", "PourFlour", "TakeWhisk", "MixDough", "KneadDough"]),
            ("stir_noodles", ["TakeLadle", "GraspWok", "StirNoodles", "ScoopNoodles", "PutDish"]),
            ("garlic_sauce", [
                "GraspKettle", "FillKettle", "PlaceKettle", "ChopGarlic", "PourSauce", "StirPan",
            ]),
            ("carrot_dish", [
                "TakeCleaver", "SliceCarrot", "PutCleaver", "GraspDish", "PutCarrot",
                "CoverDish", "SlideDish",
            ]),
            ("honey_juice", [
                "GraspMug", "TakeTeaspoon", "ScoopHoney", "PourJuice", "StirMug", "PutMug",
                "SlideMug",
            ]),
            ("garlic_noodles", [
                "GraspWok", "PourBroth", "PutWok", "CoverWok", "TakeCleaver", "ChopGarlic",
                "UncoverWok", "StirNoodles",
            ]),
            ("pancake_batter", [
                "GraspJar", "CrackEgg", "WhiskBatter", "GraspSkillet", "PourButter",
                "PutSkillet", "PourBatter", "GraspDish",
            ]),
            ("carrot_apple_salad", [
                "TakeCleaver", "CutApple", "SliceCarrot", "ChopGarlic", "PutCleaver",
                "GraspSaucer", "PourSauce", "StirPan", "GraspDish",
            ]),
        ],
        "packaging": [
            ("sticker_parcel", ["GrabParcel", "ReadBarcode", "ApplySticker"]),
            ("box_item", ["ErectCase", "GrabItem", "BoxItem", "GlueFlap"]),
            ("weigh_and_invoice", [
                "GrabParcel", "WeighParcel", "PrintInvoice", "ApplySticker", "StackCrate",
            ]),
            ("palletize_crates", [
                "LayCardboard", "StackCrate", "BuildPallet", "ShrinkWrap", "StrapBundle",
            ]),
            ("box_with_partition", [
                "ErectCase", "InsertPartition", "GrabItem", "BoxItem", "GlueFlap",
                "ApplySticker",
            ]),
            ("box_close_sticker", [
                "ErectCase", "GrabItem", "BoxItem", "CloseFlap", "ReadBarcode",
                "PrintInvoice", "ApplySticker",
            ]),
            ("load_truck", [
                "LayCardboard", "GrabParcel", "StackCrate", "BuildPallet", "LoadTruck",
                "ShrinkWrap", "StrapBundle",
            ]),
            ("fill_pouch", [
                "ErectCase", "InsertPartition", "FillPouch", "SealPouch", "BoxItem",
                "CloseFlap", "WeighParcel", "ApplySticker",
            ]),
            ("pouch_parcels", [
                "ReadBarcode", "GrabParcel", "LowerParcel", "FillPouch", "SealPouch",
                "PrintInvoice", "ApplySticker", "StackCrate",
            ]),
            ("dispatch_truck", [
                "LayCardboard", "GrabParcel", "StackCrate", "BuildPallet", "LoadTruck",
                "ShrinkWrap", "StrapBundle", "ApplySticker", "DispatchTruck",
            ]),
        ],
    },
}

# Fig. 8: the same four actions (T1 = Sequence of them) in different structures.
_F = ["PositionTorch", "IgniteArc", "ButtWeld", "InspectBead"]
FIG8: list[tuple[str, Structure]] = [
    ("fig8_flat", list(_F)),  # T1
    ("fig8_pairs", [_F[:2], _F[2:]]),  # T1a -> T1b
    ("fig8_pairs_swapped", [_F[2:], _F[:2]]),  # T1b -> T1a
    ("fig8_deep", [_F[0], [_F[1], [_F[2], _F[3]]]]),
    ("fig8_repeat2", [list(_F), list(_F)]),  # T1 -> T1
    ("fig8_repeat3", [list(_F), list(_F), list(_F)]),  # T1 -> T1 -> T1
]

# Fig. 10: source and target differ only at path 1/0 (red -> blue).
TRANSFER_PATH = "1/0"
_RED = ["PickKnife", "SliceSalmon", "PlaceSalmon"]
_BLUE = ["PickLadle", "StirSoup", "PourSoup"]
TRANSFER: list[tuple[str, str, Structure]] = [
    ("transfer_source", "transfer-source", ["GraspDish", [list(_RED), "CoverDish"], "PushDish"]),
    ("transfer_target", "transfer-target", ["GraspDish", [list(_BLUE), "CoverDish"], "PushDish"]),
    ("transfer_source_sub", "transfer-source-sub", list(_RED)),
    ("transfer_target_sub", "transfer-target-sub", list(_BLUE)),
]

HEADER = (
    "<!-- taskkb bundled corpus, generated by corpus/generate.py (MIT license). -->\n"
)


def fill(structure: Structure, actions: list[str]) -> Structure:
    """Put ``actions`` (left to right) into the action slots of ``structure``."""
    queue = list(actions)

    def walk(node: Any) -> Any:
        if isinstance(node, list):
            return [walk(child) for child in node]
        if not queue:
            raise ValueError("fewer actions than action slots")
        return queue.pop(0)

    out = walk(structure)
    if queue:
        raise ValueError(f"{len(queue)} actions left over after filling the structure")
    return out


def slots(structure: Structure) -> int:
    """Number of action slots in a structure."""
    return sum(slots(c) if isinstance(c, list) else 1 for c in structure)


def layers(structure: Structure) -> int:
    """Number of layers, the top Sequence being layer 1."""
    return 1 + max((layers(c) if isinstance(c, list) else 1) for c in structure)


def shape_text(structure: Structure) -> str:
    """A structure written compactly: ``[A,[A,A],A]``."""
    return json.dumps(structure, separators=(",", ":")).replace('"', "")


def actions_of(tree: Structure) -> list[str]:
    """The action IDs of a filled tree, in document (execution) order."""
    out: list[str] = []
    for child in tree:
        out.extend(actions_of(child) if isinstance(child, list) else [child])
    return out


def to_xml(tree_id: str, tree: Structure) -> str:
    """A filled tree as a BehaviorTree.CPP v4 document (compact form plus TreeNodesModel)."""
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        HEADER.rstrip("\n"),
        f"<root BTCPP_format=\"4\" main_tree_to_execute={quoteattr(tree_id)}>",
        f"  <BehaviorTree ID={quoteattr(tree_id)}>",
    ]

    def emit(node: Any, depth: int) -> None:
        pad = "  " * depth
        if isinstance(node, list):
            lines.append(f"{pad}<Sequence>")
            for child in node:
                emit(child, depth + 1)
            lines.append(f"{pad}</Sequence>")
        else:
            lines.append(f"{pad}<{node}/>")

    emit(tree, 2)
    lines.append("  </BehaviorTree>")
    lines.append("  <TreeNodesModel>")
    for action in dict.fromkeys(actions_of(tree)):
        lines.append(f"    <Action ID={quoteattr(action)}/>")
    lines.append("  </TreeNodesModel>")
    lines.append("</root>")
    return "\n".join(lines) + "\n"


def build() -> tuple[dict[str, str], dict[str, Any]]:
    """Every file's text by relative path, and the manifest."""
    files: dict[str, str] = {}
    entries: list[dict[str, Any]] = []
    for split, first in (("train", 1), ("test", 11)):
        for category in CATEGORIES:
            tasks = TASKS[split][category]
            if len(tasks) != len(STRUCTURES):
                raise ValueError(f"{split}/{category}: {len(tasks)} tasks, not 10")
            for k, (name, actions) in enumerate(tasks, start=1):
                tree_id = f"{PREFIX[category]}{first + k - 1:02d}_{name}"
                rel = f"{split}/{category}/{tree_id}.xml"
                files[rel] = to_xml(tree_id, fill(STRUCTURES[k], actions))
                entries.append({
                    "path": rel, "tree_id": tree_id, "category": category, "split": split,
                    "structure": k, "role": "task",
                })
    for tree_id, tree in FIG8:
        rel = f"extra/fig8/{tree_id}.xml"
        files[rel] = to_xml(tree_id, tree)
        entries.append({
            "path": rel, "tree_id": tree_id, "category": "welding", "split": "extra",
            "structure": None, "role": "fig8",
        })
    for tree_id, role, tree in TRANSFER:
        rel = f"extra/transfer/{tree_id}.xml"
        files[rel] = to_xml(tree_id, tree)
        entries.append({
            "path": rel, "tree_id": tree_id, "category": "cooking", "split": "extra",
            "structure": None, "role": role,
        })
    manifest = {
        "format": "taskkb-corpus/1",
        "description": (
            "Behavior trees in the kind of Cao & Lee's Section IV: 30 training trees and 30 "
            "test trees (welding, cooking, packaging; 10 structures), plus extras for Fig. 8 "
            "and Fig. 10. Paths are relative to this file."
        ),
        "license": "MIT",
        "structures": {
            str(k): {"actions": slots(s), "layers": layers(s), "shape": shape_text(s)}
            for k, s in STRUCTURES.items()
        },
        "transfer": {
            "source": "transfer_source",
            "target": "transfer_target",
            "source_sub": "transfer_source_sub",
            "target_sub": "transfer_target_sub",
            "path": TRANSFER_PATH,
            "factor": 6,
        },
        "files": entries,
    }
    files["manifest.json"] = json.dumps(manifest, indent=2) + "\n"
    return files, manifest


def write(out: Path) -> list[Path]:
    """Write the corpus under ``out`` and return the written paths."""
    files, _ = build()
    written = []
    for rel, text in files.items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8", newline="\n")
        written.append(path)
    return written


def main(argv: list[str]) -> int:
    """``generate.py [OUT_DIR]``: write the corpus (default: beside this script)."""
    out = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parent
    written = write(out)
    print(f"wrote {len(written)} files under {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
