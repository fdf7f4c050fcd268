"""Two robots stack, carry a 12 kg payload together and separate (see the TOML).

Run it with `cobot run examples/stack_carry`, or
`python examples/stack_carry.py`, or from code::

    from examples.stack_carry import run
    result = run(rerun="save:out/stack_carry.rrd")
"""

from launch.run import example

run, main = example(__file__)

if __name__ == "__main__":
    main()
