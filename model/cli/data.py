"""``reachcast data eth-ucy --out DIR``: the leave-one-scene-out ETH/UCY layout from the raw files in the repository."""

from __future__ import annotations

import argparse

from model.cli.help import DefaultsHelpFormatter


def add_data_parser(sub: argparse._SubParsersAction) -> None:
    from model.data.layout import DEFAULT_RAW_DIR

    p = sub.add_parser("data", help="build data layouts from the files in the repository's data/",
                       formatter_class=DefaultsHelpFormatter)
    kinds = p.add_subparsers(dest="data_command", required=True)
    eth = kinds.add_parser("eth-ucy", formatter_class=DefaultsHelpFormatter,
                           help="ETH/UCY's leave-one-scene-out layout <scene>/<split>/*.txt (what --data-dir reads)")
    eth.add_argument("--out", required=True, help="folder to write (<scene>/{train,val,test}/*.txt and SOURCE.md)")
    eth.add_argument("--raw-dir", default=str(DEFAULT_RAW_DIR),
                     help="the unique raw files (a source checkout's data/eth_ucy/raw)")
    eth.set_defaults(func=run_eth_ucy)


def run_eth_ucy(args: argparse.Namespace) -> int:
    from model.data.layout import build_layout, layout_summary

    written = build_layout(args.out, args.raw_dir)
    print(layout_summary(written))
    print(f"ETH/UCY leave-one-scene-out layout written to {args.out} (use it as --data-dir)")
    return 0
