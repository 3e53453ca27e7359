"""The paper's scenario data, once, for every test: the tests' own copy of
``docs/paper_scenarios.md`` (independent of the built-in scenario files, which
``test_scenarios.py`` checks against it).

Agents are 0-based here unless a name says 1-based; lengths [m], angles [rad], SI units.
"""

import numpy as np

NAMES = ("1", "2", "3", "4", "5", "6")
#: Height of a side-1.5 m equilateral triangle [m].
H = 1.5 * np.sin(np.pi / 3)
#: The desired shape in frame S, (6, 2) [m]: the side-3 m triangle split in four, apex up.
SHAPE = np.array([[0.0, 0.0], [-0.75, -H], [0.75, -H], [-1.5, -2 * H], [0.0, -2 * H], [1.5, -2 * H]])
#: The VRS of the position scenarios: the shape with its bottom row numbered right to left.
VRS = SHAPE[[0, 1, 2, 5, 4, 3]]
#: Graph G1 (minimally rigid, 9 edges), 1-based as in the paper, and 0-based.
G1_EDGES_1BASED = [[1, 2], [1, 3], [2, 3], [2, 4], [2, 5], [3, 5], [3, 6], [4, 5], [5, 6]]
G1_EDGES = np.array(G1_EDGES_1BASED) - 1
#: Table II: q = (x, y, phi) and qdot per robot.
Q0 = np.array([[-6, 5, np.pi / 6], [-7, 3, 0], [-5, 3, np.pi / 4], [-7, 2, np.pi / 2], [-6, 1, 3 * np.pi / 2],
               [-6, 0, np.pi / 4]])
QD0 = np.array([[1 / 4, 1 / 13, 0], [1 / 5, 1 / 5, 0], [1 / 10, 3 / 20, 0], [1 / 50, 1 / 70, 0], [1 / 7, 1 / 5, 0],
                [1 / 4, 1 / 30, 0]])
#: The robots (Section IX): base mass, arm L, wheel radius, base and wheel inertia.
ROBOT = dict(base_mass=1.5, arm=0.2, wheel_radius=0.024, base_inertia=0.0216, wheel_inertia=12.24e-6)
#: Effective translational mass m_b + 3 J_r / (2 R^2) [kg].
MASS = 1.531875
