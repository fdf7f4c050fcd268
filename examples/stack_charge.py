"""A stack of three robots charges daisy-chained from one dock (see the TOML).

Run it with `cobot run examples/stack_charge`, or
`python examples/stack_charge.py`, or from code::

    from examples.stack_charge import run
    result = run(rerun="save:out/stack_charge.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
