"""Markdown tables and figures of the benchmark scripts, built from their saved results.

``accuracy``: scripts/benchmark_accuracy.py's tables and figures from its cached cells; ``speed``:
scripts/benchmark_speed.py's speed.md and roofline figure from its JSON. They live in the package rather
than beside the scripts because the scripts are run as files (``python scripts/NAME.py``), not as a
package: a script could reach a sibling module only by putting its own folder on ``sys.path``, while the
installed package is what every script imports by normal means. matplotlib (the ``bench`` extra) is
imported only when a figure is drawn. Nothing is imported here.
"""
