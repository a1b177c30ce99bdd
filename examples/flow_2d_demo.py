"""2-D demonstration of the CurveFlow action head: linear RF vs curved paths (see flow/demo_2d.py).

Run: ``uv run python examples/flow_2d_demo.py [--steps N --seeds S --output-dir DIR]``.
"""

from lerobot_curveflow.flow.demo_2d import main

if __name__ == "__main__":
    main()
