"""
Kinematics and rigid-body dynamics of the 3-DoF endoscopic robot.

The robot has one prismatic and two revolute joints, ``q = (d1, theta2, theta3)``:

* joint ``d1`` translates ``link1`` along the ``base_link`` z axis (the insertion axis);
* joint ``theta2`` sits at ``(0, 0, d1 + l1)`` and rotates ``link2`` about the base x axis;
* ``link2`` runs ``l2`` along its own z axis to joint ``theta3``, which rotates ``link3`` about
  the rotated y axis;
* ``link3`` runs ``lend`` along its own z axis to the tip (``tip_link`` in the URDF).

Tip position. The paper gives the joint types and their order (one translational, then two
rotational), ``l1``, ``l2``, ``lend`` and the outer diameter; it names the forward kinematics
``x = Psi(q)`` (its eq. 25) without writing it out. The joint axes above and this closed form
are ours (docs/fidelity.md)::

    r(theta3) = l2 + lend * cos(theta3)
    x = lend * sin(theta3)
    y = -r * sin(theta2)
    z = d1 + l1 + r * cos(theta2)

and tip orientation ``R = Rx(theta2) @ Ry(theta3)``.

The dynamics ``M(q) qdd + C(q, qd) qd + g(q) = tau`` are closed forms derived symbolically
(``tools/derive_dynamics.py``) from the rigid-body model in :class:`RobotParameters`; they are
valid for arbitrary link masses, centres of mass and full inertia tensors, not only for the
default tubes.  ``C`` is built from the Christoffel symbols of ``M``, so ``dM/dt - 2 C`` is
exactly skew-symmetric.  Everything is plain ``math`` on Python floats (a 1 kHz hot path); the
module never imports ROS.
"""

from collections.abc import Sequence
from dataclasses import dataclass, field
import math

import numpy as np

from esd_ros.contract.errors import EsdError

JOINT_NAMES: tuple[str, str, str] = ('d1', 'theta2', 'theta3')

# Three floats: a numpy array of shape (3,) or any sequence of three numbers.
ArrayLike3 = np.ndarray | Sequence[float]

NUM_JOINTS = 3

# Default geometry (m) and material (kg/m^3). The lengths and the outer diameter are the
# paper's; the inner diameter and the steel are ours (docs/fidelity.md).
DEFAULT_L1 = 0.003
DEFAULT_L2 = 0.010
DEFAULT_LEND = 0.017
DEFAULT_OUTER_DIAMETER = 0.0037
DEFAULT_INNER_DIAMETER = 0.0028
STAINLESS_STEEL_DENSITY = 7850.0

# Default joint limits: (d1 [m], theta2 [rad], theta3 [rad]).
DEFAULT_D1_RANGE = (-0.02, 0.06)
DEFAULT_BENDING_LIMIT = 1.4
DEFAULT_INSERTION_SPEED = 0.05        # m/s
DEFAULT_BENDING_SPEED = 2.0           # rad/s
DEFAULT_INSERTION_EFFORT = 1.0        # N
DEFAULT_BENDING_EFFORT = 0.1          # N m

# Inverse kinematics accepts points whose solution violates a limit by at most this much
# (rounding of FK/IK round trips at the limit); such solutions are clipped onto the limit.
IK_LIMIT_TOLERANCE = 1e-12
_FLOAT64 = np.dtype(np.float64)


def _as_float3(value: ArrayLike3, name: str) -> tuple[float, float, float]:
    """
    Convert an array-like of three numbers into three Python floats.

    :param value: A numpy array of shape ``(3,)`` or a sequence of three numbers.
    :param name: Argument name used in the error message.
    :return: The three components as Python floats.
    :raises ValueError: If ``value`` does not hold exactly three scalars.
    """
    try:
        if type(value) is np.ndarray and value.dtype is _FLOAT64 and value.ndim == 1:
            a, b, c = value.tolist()  # already Python floats: the common, 1 kHz case
            return a, b, c
        a, b, c = value.tolist() if isinstance(value, np.ndarray) else value
        return float(a), float(b), float(c)
    except (TypeError, ValueError) as exc:
        raise ValueError(f'{name} must be 3 floats (shape (3,)), got {value!r}') from exc


def _require_finite(values: Sequence[float], name: str) -> None:
    """
    Raise if any value is NaN or infinite.

    :param values: Values to check.
    :param name: Name used in the error message.
    :raises ValueError: If a value is not finite.
    """
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f'{name} must be finite, got {tuple(values)!r}')


@dataclass(frozen=True)
class LinkInertia:
    """
    Inertial parameters of one rigid link, expressed in its own link frame.

    :param mass: Link mass in kg (> 0).
    :param com: Centre of mass in m, in the link frame.
    :param inertia: ``(ixx, ixy, ixz, iyy, iyz, izz)`` about the centre of mass, axes parallel
        to the link frame, in kg m^2 (URDF convention); must be positive definite.
    """

    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]

    def __post_init__(self) -> None:
        """Normalise to float tuples and validate."""
        mass = float(self.mass)
        com = tuple(float(c) for c in self.com)
        inertia = tuple(float(i) for i in self.inertia)
        if len(com) != NUM_JOINTS or len(inertia) != 6:
            raise ValueError(f'com needs 3 and inertia 6 entries, got {com!r}, {inertia!r}')
        _require_finite((mass, *com, *inertia), 'link inertia')
        if mass <= 0.0:
            raise ValueError(f'link mass must be > 0 kg, got {mass!r}')
        ixx, ixy, ixz, iyy, iyz, izz = inertia
        tensor = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        if np.linalg.eigvalsh(tensor)[0] <= 0.0:
            raise ValueError(f'inertia tensor must be positive definite, got {inertia!r}')
        object.__setattr__(self, 'mass', mass)
        object.__setattr__(self, 'com', com)
        object.__setattr__(self, 'inertia', inertia)

    @classmethod
    def tube(cls, length: float, outer_diameter: float, inner_diameter: float,
             density: float) -> 'LinkInertia':
        """
        Build a uniform hollow cylinder starting at the frame origin and running along +z.

        ``m = density * pi / 4 * (Do^2 - Di^2) * L``, COM at ``(0, 0, L / 2)``,
        ``ixx = iyy = m / 12 * (3 (Ro^2 + Ri^2) + L^2)``, ``izz = m / 2 * (Ro^2 + Ri^2)``,
        products of inertia zero.

        :param length: Tube length ``L`` in m.
        :param outer_diameter: Outer diameter ``Do`` in m.
        :param inner_diameter: Inner (working channel) diameter ``Di`` in m.
        :param density: Material density in kg/m^3.
        :return: The tube's inertial parameters.
        """
        r_out = outer_diameter / 2.0
        r_in = inner_diameter / 2.0
        radii_sq = r_out * r_out + r_in * r_in
        mass = density * math.pi * (r_out * r_out - r_in * r_in) * length
        i_transverse = mass / 12.0 * (3.0 * radii_sq + length * length)
        i_axial = mass / 2.0 * radii_sq
        return cls(mass=mass, com=(0.0, 0.0, length / 2.0),
                   inertia=(i_transverse, 0.0, 0.0, i_transverse, 0.0, i_axial))


def tube_links(l1: float = DEFAULT_L1, l2: float = DEFAULT_L2, lend: float = DEFAULT_LEND,
               outer_diameter: float = DEFAULT_OUTER_DIAMETER,
               inner_diameter: float = DEFAULT_INNER_DIAMETER,
               density: float = STAINLESS_STEEL_DENSITY,
               ) -> tuple[LinkInertia, LinkInertia, LinkInertia]:
    """
    Derive the three link inertias from the geometry (each link a uniform steel tube).

    With the defaults (Do = 3.7 mm, Di = 2.8 mm, 7850 kg/m^3, i.e. 0.036068 kg/m):

    * link1 (L = l1 = 3 mm): m = 1.0820e-4 kg, COM (0, 0, 0.0015),
      ixx = iyy = 2.2675e-10, izz = 2.9120e-10 kg m^2;
    * link2 (L = l2 = 10 mm): m = 3.6067e-4 kg, COM (0, 0, 0.005),
      ixx = iyy = 3.4910e-9, izz = 9.7067e-10 kg m^2;
    * link3 (L = lend = 17 mm): m = 6.1315e-4 kg, COM (0, 0, 0.0085),
      ixx = iyy = 1.5592e-8, izz = 1.6501e-9 kg m^2.

    :param l1: Length of link1 (joint 1 origin to joint 2) in m.
    :param l2: Length of link2 (joint 2 to joint 3) in m.
    :param lend: Length of link3 (joint 3 to the tip) in m.
    :param outer_diameter: Tube outer diameter in m.
    :param inner_diameter: Working-channel diameter in m.
    :param density: Material density in kg/m^3.
    :return: ``(link1, link2, link3)`` inertias, each in its own link frame.
    """
    return (LinkInertia.tube(l1, outer_diameter, inner_diameter, density),
            LinkInertia.tube(l2, outer_diameter, inner_diameter, density),
            LinkInertia.tube(lend, outer_diameter, inner_diameter, density))


@dataclass(frozen=True)
class JointLimits:
    """
    Joint limits in the order of :data:`JOINT_NAMES`.

    :param lower: Lower position limits (m, rad, rad).
    :param upper: Upper position limits (m, rad, rad).
    :param velocity: Velocity limits (m/s, rad/s, rad/s), > 0.
    :param effort: Force / torque limits (N, N m, N m), > 0.
    """

    lower: tuple[float, float, float] = (DEFAULT_D1_RANGE[0], -DEFAULT_BENDING_LIMIT,
                                         -DEFAULT_BENDING_LIMIT)
    upper: tuple[float, float, float] = (DEFAULT_D1_RANGE[1], DEFAULT_BENDING_LIMIT,
                                         DEFAULT_BENDING_LIMIT)
    velocity: tuple[float, float, float] = (DEFAULT_INSERTION_SPEED, DEFAULT_BENDING_SPEED,
                                            DEFAULT_BENDING_SPEED)
    effort: tuple[float, float, float] = (DEFAULT_INSERTION_EFFORT, DEFAULT_BENDING_EFFORT,
                                          DEFAULT_BENDING_EFFORT)

    def __post_init__(self) -> None:
        """Normalise to float tuples and validate."""
        for name in ('lower', 'upper', 'velocity', 'effort'):
            values = _as_float3(getattr(self, name), name)
            _require_finite(values, name)
            object.__setattr__(self, name, values)
        for i, joint in enumerate(JOINT_NAMES):
            if not self.lower[i] < self.upper[i]:
                raise ValueError(f'{joint}: lower limit {self.lower[i]!r} must be < upper '
                                 f'limit {self.upper[i]!r}')
            if self.velocity[i] <= 0.0 or self.effort[i] <= 0.0:
                raise ValueError(f'{joint}: velocity and effort limits must be > 0, got '
                                 f'{self.velocity[i]!r}, {self.effort[i]!r}')


# Geometry the default tube inertias belong to (used to detect inconsistent parameters).
_DEFAULT_GEOMETRY = {
    'l1': DEFAULT_L1, 'l2': DEFAULT_L2, 'lend': DEFAULT_LEND,
    'outer_diameter': DEFAULT_OUTER_DIAMETER, 'inner_diameter': DEFAULT_INNER_DIAMETER,
    'density': STAINLESS_STEEL_DENSITY,
}


@dataclass(frozen=True)
class RobotParameters:
    """
    Geometry, inertia, gravity and limits of the endoscopic robot.

    **Links.** By default every link is a uniform stainless-steel tube (outer diameter 3.7 mm,
    the paper's; 2.8 mm working channel and 7850 kg/m^3, ours) of the link's length, see
    :func:`tube_links`:
    link1 1.0820e-4 kg, link2 3.6067e-4 kg, link3 6.1315e-4 kg (total 1.0820e-3 kg). The
    plain constructor uses the tubes of the *default* geometry; to change ``l1``, ``l2``,
    ``lend``, the diameters or the density use :meth:`from_geometry` (or pass ``links``
    explicitly) -- a changed geometry with the default tubes is rejected as inconsistent.

    **Gravity defaults to zero on purpose** (the paper's simulated dynamics include a gravity
    term, ``G(q)`` in its eq. 26; docs/fidelity.md). The paper's model-free velocity controller
    ``u = -kd J^+ (x' - xs')`` has no gravity compensation, and on these sub-gram links gravity
    (about 1.1e-2 N on ``d1``, 1.3e-4 N m on ``theta2``) would be as large as or larger than
    the damping force of any gain that is stable at 1 kHz (bending joints: kd < ~5e-5 N m s,
    i.e. ~1e-4 N m at 2 rad/s; see :meth:`EndoscopeRobot.step`); in ESD the bending section
    is supported by the shaft and the tissue.
    Gravity is nevertheless a full, tested model term: set ``gravity`` (m/s^2, in
    ``base_link``) to study it as a bounded disturbance.

    **Limits.** ``d1`` in [-0.02, 0.06] m, ``theta2`` and ``theta3`` in [-1.4, 1.4] rad, speed
    limits 0.05 m/s and 2 rad/s. The effort limits (1 N, 0.1 N m, 0.1 N m) are deliberately
    generous: a velocity loop of bandwidth 100 1/s (``tau = M * 100 1/s * qd``) reaching full
    speed needs ~5.4e-3 N on ``d1`` (1.082e-3 kg) and ~4.8e-5 / 1.2e-5 N m on ``theta2`` /
    ``theta3`` (M11 <= 2.4e-7, M22 = 6.0e-8 kg m^2); even 1 g gravity needs only ~1.1e-2 N
    and ~1.3e-4 N m. The limits are ~100x above the largest of these.

    :param l1: Joint 1 origin to joint 2 (m).
    :param l2: Joint 2 to joint 3 (m).
    :param lend: Joint 3 to the tip (m).
    :param outer_diameter: Outer diameter of the instrument (m).
    :param inner_diameter: Working-channel diameter (m).
    :param density: Tube material density (kg/m^3).
    :param links: Inertias of link1, link2, link3, each in its own link frame.
    :param gravity: Gravitational acceleration in ``base_link`` (m/s^2).
    :param joint_limits: Position, velocity and effort limits.
    """

    l1: float = DEFAULT_L1
    l2: float = DEFAULT_L2
    lend: float = DEFAULT_LEND
    outer_diameter: float = DEFAULT_OUTER_DIAMETER
    inner_diameter: float = DEFAULT_INNER_DIAMETER
    density: float = STAINLESS_STEEL_DENSITY
    links: tuple[LinkInertia, LinkInertia, LinkInertia] = field(default_factory=tube_links)
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joint_limits: JointLimits = field(default_factory=JointLimits)

    def __post_init__(self) -> None:
        """Normalise to floats and validate geometry/inertia consistency."""
        for name in _DEFAULT_GEOMETRY:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {value!r}')
            object.__setattr__(self, name, value)
        if not self.inner_diameter < self.outer_diameter:
            raise ValueError(f'inner_diameter {self.inner_diameter!r} m must be < '
                             f'outer_diameter {self.outer_diameter!r} m')
        links = tuple(self.links)
        if len(links) != NUM_JOINTS or not all(isinstance(k, LinkInertia) for k in links):
            raise ValueError(f'links must be 3 LinkInertia, got {self.links!r}')
        object.__setattr__(self, 'links', links)
        gravity = _as_float3(self.gravity, 'gravity')
        _require_finite(gravity, 'gravity')
        object.__setattr__(self, 'gravity', gravity)
        if not isinstance(self.joint_limits, JointLimits):
            raise ValueError(f'joint_limits must be JointLimits, got {self.joint_limits!r}')
        custom_geometry = any(getattr(self, name) != value
                              for name, value in _DEFAULT_GEOMETRY.items())
        if custom_geometry and links == tube_links():
            raise ValueError('geometry differs from the default but links are the default '
                             'tubes; use RobotParameters.from_geometry(...) or pass links')

    @classmethod
    def from_geometry(cls, l1: float = DEFAULT_L1, l2: float = DEFAULT_L2,
                      lend: float = DEFAULT_LEND,
                      outer_diameter: float = DEFAULT_OUTER_DIAMETER,
                      inner_diameter: float = DEFAULT_INNER_DIAMETER,
                      density: float = STAINLESS_STEEL_DENSITY,
                      gravity: tuple[float, float, float] = (0.0, 0.0, 0.0),
                      joint_limits: JointLimits | None = None) -> 'RobotParameters':
        """
        Build parameters whose link inertias are the tubes of the given geometry.

        :param l1: Joint 1 origin to joint 2 (m).
        :param l2: Joint 2 to joint 3 (m).
        :param lend: Joint 3 to the tip (m).
        :param outer_diameter: Outer diameter (m).
        :param inner_diameter: Working-channel diameter (m).
        :param density: Material density (kg/m^3).
        :param gravity: Gravity in ``base_link`` (m/s^2).
        :param joint_limits: Limits, defaults to :class:`JointLimits()`.
        :return: Consistent parameters.
        """
        links = tube_links(l1, l2, lend, outer_diameter, inner_diameter, density)
        return cls(l1=l1, l2=l2, lend=lend, outer_diameter=outer_diameter,
                   inner_diameter=inner_diameter, density=density, links=links,
                   gravity=gravity,
                   joint_limits=JointLimits() if joint_limits is None else joint_limits)


class UnreachableError(EsdError, ValueError):
    """A Cartesian target has no inverse-kinematics solution within the joint limits."""


class EndoscopeRobot:
    """
    Closed-form kinematics and dynamics of the endoscope, ``q = (d1, theta2, theta3)``.

    Dynamics: ``M(q) qdd + C(q, qd) qd + g(q) = tau`` with ``g = dV/dq``. Writing the link-3
    centre of mass as ``(a, b, c)`` in the link-3 frame and link 2's as ``(c2x, c2y, c2z)``,
    the only configuration dependence is through

    * ``k = m3 (a cos theta3 + c sin theta3)`` (first moment of link 3 along link-2 x),
    * ``h = m3 (c cos theta3 - a sin theta3)`` (its part along link-2 z, ``dk/dtheta3 = h``),
    * ``A = m2 c2y + m3 b`` and ``B = m2 c2z + m3 l2`` (constant),

    giving ``M00 = m1 + m2 + m3``, ``M01 = A cos theta2 - (B + h) sin theta2``,
    ``M02 = -k cos theta2``, ``M11 = K0 + K1 cos^2 + K2 cos + K3 sin cos + K4 sin`` (of theta3),
    ``M12 = E cos theta3 + F sin theta3``, ``M22`` constant (see :meth:`_compute_constants`).
    ``M`` does not depend on ``d1``.
    """

    def __init__(self, parameters: RobotParameters | None = None) -> None:
        """
        Create the model.

        :param parameters: Robot parameters; :class:`RobotParameters()` if ``None``.
        """
        self._parameters = RobotParameters() if parameters is None else parameters
        if not isinstance(self._parameters, RobotParameters):
            raise TypeError(f'parameters must be RobotParameters, got {parameters!r}')
        self._compute_constants()

    @property
    def parameters(self) -> RobotParameters:
        """
        Return the (immutable) robot parameters.

        :return: The parameters this model was built from.
        """
        return self._parameters

    def _compute_constants(self) -> None:
        """Precompute the configuration-independent coefficients of M, g and V."""
        p = self._parameters
        link1, link2, link3 = p.links
        m1, m2, m3 = link1.mass, link2.mass, link3.mass
        c1x, c1y, c1z = link1.com
        c2x, c2y, c2z = link2.com
        a, b, c = link3.com
        i2xx = link2.inertia[0]
        i3xx, i3xy, i3xz, i3yy, i3yz, i3zz = link3.inertia
        self._l1 = p.l1
        self._l2 = p.l2
        self._lend = p.lend
        self._m_total = m1 + m2 + m3
        self._sqrt_m_total = math.sqrt(self._m_total)  # M00 does not depend on q
        self._m23 = m2 + m3
        self._m3a = m3 * a
        self._m3c = m3 * c
        self._a_const = m2 * c2y + m3 * b
        self._b_const = m2 * c2z + m3 * p.l2
        self._k0 = (i2xx + i3zz + m2 * (c2y * c2y + c2z * c2z)
                    + m3 * (a * a + b * b + p.l2 * p.l2))
        self._k1 = i3xx - i3zz + m3 * (c * c - a * a)
        self._k2 = 2.0 * m3 * c * p.l2
        self._k3 = 2.0 * (i3xz - m3 * a * c)
        self._k4 = -2.0 * m3 * a * p.l2
        self._e = i3xy - m3 * a * b
        self._f = i3yz - m3 * b * c
        self._m22 = i3yy + m3 * (a * a + c * c)
        # First moments of mass that do not move with theta3: link1 (base frame offsets) and
        # link 2's x (the rotation about x leaves it unchanged).
        self._x0 = m1 * c1x + m2 * c2x
        self._y1 = m1 * c1y
        self._z1 = m1 * c1z + self._m23 * p.l1
        self._gx, self._gy, self._gz = p.gravity
        self._lower = p.joint_limits.lower
        self._upper = p.joint_limits.upper

    # ------------------------------------------------------------------ kinematics

    def forward_kinematics(self, q: ArrayLike3) -> np.ndarray:
        """
        Compute the tip position in ``base_link``.

        :param q: Joint positions ``(d1, theta2, theta3)`` in m, rad, rad.
        :return: Tip position ``(x, y, z)`` in m, shape ``(3,)``.
        """
        d1, t2, t3 = _as_float3(q, 'q')
        r = self._l2 + self._lend * math.cos(t3)
        return np.array((self._lend * math.sin(t3), -r * math.sin(t2),
                         d1 + self._l1 + r * math.cos(t2)))

    def tip_quaternion(self, q: ArrayLike3) -> tuple[float, float, float, float]:
        """
        Compute the tip orientation ``Rx(theta2) @ Ry(theta3)`` as a unit quaternion.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :return: Quaternion ``(x, y, z, w)`` (ROS / geometry_msgs order).
        """
        _, t2, t3 = _as_float3(q, 'q')
        s2, c2 = math.sin(t2 / 2.0), math.cos(t2 / 2.0)
        s3, c3 = math.sin(t3 / 2.0), math.cos(t3 / 2.0)
        return (s2 * c3, c2 * s3, s2 * s3, c2 * c3)

    def jacobian(self, q: ArrayLike3) -> np.ndarray:
        """
        Compute the translational tip Jacobian ``d(x, y, z) / d(d1, theta2, theta3)``.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :return: Jacobian of shape ``(3, 3)``, rows x, y, z, columns the joints.
        """
        _, t2, t3 = _as_float3(q, 'q')
        return np.array(self._jacobian_rows(t2, t3))

    def _jacobian_rows(self, t2: float, t3: float) -> tuple[
            tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
        """
        Evaluate the Jacobian on floats (the 1 kHz path of the controller).

        :param t2: ``theta2``.
        :param t3: ``theta3``.
        :return: The rows x, y, z of :meth:`jacobian`, as float tuples.
        """
        s2, c2 = math.sin(t2), math.cos(t2)
        s3, c3 = math.sin(t3), math.cos(t3)
        r = self._l2 + self._lend * c3
        lend_s3 = self._lend * s3
        return ((0.0, 0.0, self._lend * c3),
                (0.0, -r * c2, lend_s3 * s2),
                (1.0, -r * s2, -lend_s3 * c2))

    def _tip_motion(self, d1: float, t2: float, t3: float, v0: float, v1: float, v2: float,
                    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float],
                               tuple[float, float, float]]:
        """
        Evaluate tip position, orientation and linear velocity at once, on floats.

        The position and quaternion are the same floats as :meth:`forward_kinematics` and
        :meth:`tip_quaternion` (the same operations); the velocity is ``J(q) q'`` with each row's
        sum taken left to right, skipping the Jacobian's constant zero and one entries.

        :param d1: ``d1``.
        :param t2: ``theta2``.
        :param t3: ``theta3``.
        :param v0: ``d1'``.
        :param v1: ``theta2'``.
        :param v2: ``theta3'``.
        :return: ``(position, quaternion (x, y, z, w), velocity)``.
        """
        lend = self._lend
        s2, c2 = math.sin(t2), math.cos(t2)
        s3, c3 = math.sin(t3), math.cos(t3)
        r = self._l2 + lend * c3
        lend_s3 = lend * s3
        hs2, hc2 = math.sin(t2 / 2.0), math.cos(t2 / 2.0)
        hs3, hc3 = math.sin(t3 / 2.0), math.cos(t3 / 2.0)
        return (
            (lend * s3, -r * s2, d1 + self._l1 + r * c2),
            (hs2 * hc3, hc2 * hs3, hs2 * hs3, hc2 * hc3),
            (lend * c3 * v2, -r * c2 * v1 + lend_s3 * s2 * v2,
             v0 + -r * s2 * v1 + -lend_s3 * c2 * v2),
        )

    def inverse_kinematics(self, position: ArrayLike3) -> np.ndarray:
        """
        Solve for the joints that put the tip at ``position``.

        Uses the branch ``|theta2| < pi/2``, ``|theta3| < pi/2``; since the default bending
        limits (1.4 rad) lie inside that branch, the solution is the unique one within the
        joint limits. Solutions within :data:`IK_LIMIT_TOLERANCE` of a limit are clipped onto it.

        :param position: Tip position ``(x, y, z)`` in ``base_link``, m.
        :return: Joint positions ``(d1, theta2, theta3)``, shape ``(3,)``.
        :raises UnreachableError: If the point is outside the workspace of the branch or the
            solution violates a joint limit (the message names the coordinate and numbers).
        """
        x, y, z = _as_float3(position, 'position')
        _require_finite((x, y, z), 'position')
        lend, l2 = self._lend, self._l2
        if abs(x) > lend:
            raise UnreachableError(f'x = {x!r} m is out of reach: |x| must be <= lend = '
                                   f'{lend!r} m')
        t3 = math.asin(x / lend)
        r = l2 + lend * math.cos(t3)
        if abs(y) > r:
            raise UnreachableError(f'y = {y!r} m is out of reach: for x = {x!r} m '
                                   f'(theta3 = {t3!r} rad) |y| must be <= r = l2 + lend '
                                   f'cos(theta3) = {r!r} m')
        t2 = math.asin(-y / r)
        d1 = z - self._l1 - r * math.cos(t2)
        solution = [d1, t2, t3]
        for i, joint in enumerate(JOINT_NAMES):
            lo, hi = self._lower[i], self._upper[i]
            value = solution[i]
            if value < lo - IK_LIMIT_TOLERANCE or value > hi + IK_LIMIT_TOLERANCE:
                raise UnreachableError(
                    f'position ({x!r}, {y!r}, {z!r}) m needs {joint} = {value!r}, outside '
                    f'its joint limits [{lo!r}, {hi!r}]')
            solution[i] = min(max(value, lo), hi)
        return np.array(solution)

    # ------------------------------------------------------------------ dynamics

    def _mass_entries(self, s2: float, c2: float, s3: float, c3: float,
                      ) -> tuple[float, float, float, float, float, float]:
        """
        Evaluate the configuration-dependent entries of M and the moments ``k``, ``h``.

        :param s2: ``sin(theta2)``.
        :param c2: ``cos(theta2)``.
        :param s3: ``sin(theta3)``.
        :param c3: ``cos(theta3)``.
        :return: ``(M01, M02, M11, M12, k, h)``.
        """
        k = self._m3a * c3 + self._m3c * s3
        h = self._m3c * c3 - self._m3a * s3
        m01 = self._a_const * c2 - (self._b_const + h) * s2
        m02 = -k * c2
        m11 = self._k0 + c3 * (self._k1 * c3 + self._k2) + s3 * (self._k3 * c3 + self._k4)
        m12 = self._e * c3 + self._f * s3
        return m01, m02, m11, m12, k, h

    def mass_matrix(self, q: ArrayLike3) -> np.ndarray:
        """
        Compute the joint-space inertia matrix.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :return: Symmetric positive definite ``M(q)``, shape ``(3, 3)``.
        """
        _, t2, t3 = _as_float3(q, 'q')
        m01, m02, m11, m12, _, _ = self._mass_entries(
            math.sin(t2), math.cos(t2), math.sin(t3), math.cos(t3))
        return np.array(((self._m_total, m01, m02), (m01, m11, m12), (m02, m12, self._m22)))

    def _christoffel_terms(self, s2: float, c2: float, s3: float, c3: float, k: float,
                           h: float) -> tuple[float, float, float, float, float]:
        """
        Evaluate the non-zero partial derivatives of M.

        ``P = dM01/dtheta2``, ``Q = dM02/dtheta2 = dM01/dtheta3``, ``S = dM02/dtheta3``,
        ``U = dM11/dtheta3``, ``W = dM12/dtheta3``; all other derivatives vanish.

        :param s2: ``sin(theta2)``.
        :param c2: ``cos(theta2)``.
        :param s3: ``sin(theta3)``.
        :param c3: ``cos(theta3)``.
        :param k: ``m3 (a cos theta3 + c sin theta3)``.
        :param h: ``m3 (c cos theta3 - a sin theta3)``.
        :return: ``(P, Q, S, U, W)``.
        """
        p_term = -self._a_const * s2 - (self._b_const + h) * c2
        q_term = k * s2
        s_term = -h * c2
        u_term = (s3 * (-2.0 * self._k1 * c3 - self._k2) + self._k3 * (c3 * c3 - s3 * s3)
                  + self._k4 * c3)
        w_term = self._f * c3 - self._e * s3
        return p_term, q_term, s_term, u_term, w_term

    def coriolis_matrix(self, q: ArrayLike3, qd: ArrayLike3) -> np.ndarray:
        """
        Compute the Coriolis/centrifugal matrix from the Christoffel symbols of M.

        ``C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k``, so that
        ``dM/dt - 2 C`` is exactly skew-symmetric. Explicitly, with ``(P, Q, S, U, W)`` from
        :meth:`_christoffel_terms` and ``v = qd``::

            C = [[0, P v1 + Q v2, Q v1 + S v2],
                 [0, U v2 / 2,    U v1 / 2 + W v2],
                 [0, -U v1 / 2,   0]]

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :param qd: Joint velocities (m/s, rad/s, rad/s).
        :return: ``C(q, qd)``, shape ``(3, 3)``.
        """
        _, t2, t3 = _as_float3(q, 'q')
        _, v1, v2 = _as_float3(qd, 'qd')
        s2, c2, s3, c3 = math.sin(t2), math.cos(t2), math.sin(t3), math.cos(t3)
        k = self._m3a * c3 + self._m3c * s3
        h = self._m3c * c3 - self._m3a * s3
        p_term, q_term, s_term, u_term, w_term = self._christoffel_terms(s2, c2, s3, c3, k, h)
        half_u = 0.5 * u_term
        return np.array(((0.0, p_term * v1 + q_term * v2, q_term * v1 + s_term * v2),
                         (0.0, half_u * v2, half_u * v1 + w_term * v2),
                         (0.0, -half_u * v1, 0.0)))

    def _gravity_entries(self, s2: float, c2: float, k: float, h: float,
                         ) -> tuple[float, float, float]:
        """
        Evaluate ``g(q) = dV/dq``.

        :param s2: ``sin(theta2)``.
        :param c2: ``cos(theta2)``.
        :param k: ``m3 (a cos theta3 + c sin theta3)``.
        :param h: ``m3 (c cos theta3 - a sin theta3)``.
        :return: ``(g0, g1, g2)``.
        """
        gx, gy, gz = self._gx, self._gy, self._gz
        y_moment = self._a_const
        z_moment = self._b_const + h
        g0 = -gz * self._m_total
        g1 = s2 * (gy * y_moment + gz * z_moment) + c2 * (gy * z_moment - gz * y_moment)
        g2 = k * (gz * c2 - gy * s2) - gx * h
        return g0, g1, g2

    def gravity_vector(self, q: ArrayLike3) -> np.ndarray:
        """
        Compute the generalized gravity force ``g(q) = dV/dq``.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :return: ``g(q)`` in N, N m, N m, shape ``(3,)``; zero for the default zero gravity.
        """
        _, t2, t3 = _as_float3(q, 'q')
        s3, c3 = math.sin(t3), math.cos(t3)
        k = self._m3a * c3 + self._m3c * s3
        h = self._m3c * c3 - self._m3a * s3
        return np.array(self._gravity_entries(math.sin(t2), math.cos(t2), k, h))

    def kinetic_energy(self, q: ArrayLike3, qd: ArrayLike3) -> float:
        """
        Compute the kinetic energy ``qd^T M(q) qd / 2``.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :param qd: Joint velocities.
        :return: Kinetic energy in J.
        """
        _, t2, t3 = _as_float3(q, 'q')
        v0, v1, v2 = _as_float3(qd, 'qd')
        m01, m02, m11, m12, _, _ = self._mass_entries(
            math.sin(t2), math.cos(t2), math.sin(t3), math.cos(t3))
        return (0.5 * (self._m_total * v0 * v0 + m11 * v1 * v1 + self._m22 * v2 * v2)
                + v0 * (m01 * v1 + m02 * v2) + m12 * v1 * v2)

    def potential_energy(self, q: ArrayLike3) -> float:
        """
        Compute the gravitational potential ``V(q) = -gravity . sum_i m_i p_com_i(q)``.

        The reference is ``V = 0`` at the ``base_link`` origin for all masses.

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :return: Potential energy in J.
        """
        d1, t2, t3 = _as_float3(q, 'q')
        s2, c2, s3, c3 = math.sin(t2), math.cos(t2), math.sin(t3), math.cos(t3)
        k = self._m3a * c3 + self._m3c * s3
        h = self._m3c * c3 - self._m3a * s3
        y_moment = self._a_const
        z_moment = self._b_const + h
        moment_x = self._x0 + k
        moment_y = self._y1 + c2 * y_moment - s2 * z_moment
        moment_z = self._m_total * d1 + self._z1 + s2 * y_moment + c2 * z_moment
        return -(self._gx * moment_x + self._gy * moment_y + self._gz * moment_z)

    def _accelerations(self, t2: float, t3: float, v0: float, v1: float, v2: float,
                       tau: Sequence[float]) -> tuple[float, float, float]:
        """
        Solve ``M qdd = tau - C qd - g`` with an unrolled 3x3 Cholesky factorisation.

        :param t2: ``theta2``.
        :param t3: ``theta3``.
        :param v0: ``d1'``.
        :param v1: ``theta2'``.
        :param v2: ``theta3'``.
        :param tau: Joint force / torques.
        :return: ``qdd`` as three floats.
        """
        s2, c2, s3, c3 = math.sin(t2), math.cos(t2), math.sin(t3), math.cos(t3)
        m01, m02, m11, m12, k, h = self._mass_entries(s2, c2, s3, c3)
        p_term, q_term, s_term, u_term, w_term = self._christoffel_terms(s2, c2, s3, c3, k, h)
        g0, g1, g2 = self._gravity_entries(s2, c2, k, h)
        # C(q, qd) qd from the Christoffel form (see coriolis_matrix).
        b0 = tau[0] - (p_term * v1 * v1 + 2.0 * q_term * v1 * v2 + s_term * v2 * v2) - g0
        b1 = tau[1] - (u_term * v1 + w_term * v2) * v2 - g1
        b2 = tau[2] + 0.5 * u_term * v1 * v1 - g2
        l00 = self._sqrt_m_total
        l10 = m01 / l00
        l20 = m02 / l00
        l11 = math.sqrt(m11 - l10 * l10)
        l21 = (m12 - l20 * l10) / l11
        l22 = math.sqrt(self._m22 - l20 * l20 - l21 * l21)
        y0 = b0 / l00
        y1 = (b1 - l10 * y0) / l11
        y2 = (b2 - l20 * y0 - l21 * y1) / l22
        a2 = y2 / l22
        a1 = (y1 - l21 * a2) / l11
        a0 = (y0 - l10 * a1 - l20 * a2) / l00
        return a0, a1, a2

    def forward_dynamics(self, q: ArrayLike3, qd: ArrayLike3, tau: ArrayLike3) -> np.ndarray:
        """
        Compute the joint accelerations ``qdd = M^-1 (tau - C qd - g)`` (no friction).

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :param qd: Joint velocities.
        :param tau: Joint force / torques (N, N m, N m).
        :return: ``qdd`` (m/s^2, rad/s^2, rad/s^2), shape ``(3,)``.
        """
        _, t2, t3 = _as_float3(q, 'q')
        v0, v1, v2 = _as_float3(qd, 'qd')
        return np.array(self._accelerations(t2, t3, v0, v1, v2, _as_float3(tau, 'tau')))

    def step(self, q: ArrayLike3, qd: ArrayLike3, tau: ArrayLike3, dt: float,
             ) -> tuple[np.ndarray, np.ndarray]:
        """
        Advance the plant by one step with zero-order-hold ``tau``.

        Semi-implicit (symplectic) Euler: ``qd+ = qd + dt qdd(q, qd, tau)``, then
        ``q+ = q + dt qd+``. Pure float arithmetic, hence deterministic (bitwise identical
        outputs for identical inputs). Position and effort limits are not enforced here. A
        damping loop ``tau = -kd (qd - qd_ref)`` is stable with this integrator only if roughly
        ``kd dt / m_eff < 2`` for the smallest effective inertia ``m_eff = 1 / (M^-1)_ii``
        (within the default limits down to 2.7e-4 kg for ``d1``, 2.4e-8 and 3.6e-8 kg m^2 for
        ``theta2`` and ``theta3``).

        :param q: Joint positions ``(d1, theta2, theta3)``.
        :param qd: Joint velocities.
        :param tau: Joint force / torques held over the step.
        :param dt: Step length in s (> 0).
        :return: ``(q+, qd+)``, each of shape ``(3,)``.
        """
        q_floats = _as_float3(q, 'q')
        qd_floats = _as_float3(qd, 'qd')
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f'dt must be finite and > 0 s, got {dt!r}')
        q_next, qd_next = self._step_floats(q_floats, qd_floats, _as_float3(tau, 'tau'), dt)
        return np.array(q_next), np.array(qd_next)

    def _step_floats(
        self,
        q: Sequence[float],
        qd: Sequence[float],
        tau: Sequence[float],
        dt: float,
    ) -> tuple[Sequence[float], Sequence[float]]:
        """
        Do :meth:`step` on floats already validated (the plant's 1 kHz path).

        Subclasses that change the integration (:class:`esd_ros.core.limits.JointLimitedRobot`)
        override this, so :meth:`step` and the plant's fast path stay the same model.

        :param q: ``(d1, theta2, theta3)``.
        :param qd: Joint velocities.
        :param tau: Joint force / torques held over the step.
        :param dt: Step length in s, finite and > 0.
        :return: ``(q+, qd+)`` as float tuples.
        """
        d1, t2, t3 = q
        v0, v1, v2 = qd
        a0, a1, a2 = self._accelerations(t2, t3, v0, v1, v2, tau)
        v0 += dt * a0
        v1 += dt * a1
        v2 += dt * a2
        return (d1 + dt * v0, t2 + dt * v1, t3 + dt * v2), (v0, v1, v2)
