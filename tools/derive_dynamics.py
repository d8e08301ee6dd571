#!/usr/bin/env python3
"""
Derive the endoscope's rigid-body dynamics symbolically (development aid, needs sympy).

Builds the Lagrangian of the three links with fully general inertial parameters (mass, centre
of mass and full inertia tensor per link, arbitrary gravity vector), derives ``M(q)``, the
Christoffel-symbol Coriolis matrix ``C(q, qd)``, ``g(q) = dV/dq`` and ``V(q)``, and proves that
the grouped closed forms hand-coded in ``esd_ros/model/robot.py`` are identical to them.

Run: ``/work/venv/bin/python tools/derive_dynamics.py`` (prints the expressions; exits non-zero
if a closed form disagrees). The shipped module does not import sympy.
"""

import sys

import sympy as sp

NUM_JOINTS = 3


def rot_x(angle: sp.Expr) -> sp.Matrix:
    """
    Return the rotation matrix about x.

    :param angle: Rotation angle.
    :return: 3x3 rotation matrix.
    """
    c, s = sp.cos(angle), sp.sin(angle)
    return sp.Matrix([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: sp.Expr) -> sp.Matrix:
    """
    Return the rotation matrix about y.

    :param angle: Rotation angle.
    :return: 3x3 rotation matrix.
    """
    c, s = sp.cos(angle), sp.sin(angle)
    return sp.Matrix([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def link_symbols(index: int) -> tuple[sp.Symbol, sp.Matrix, sp.Matrix]:
    """
    Create the general inertial symbols of one link.

    :param index: Link number (1..3).
    :return: ``(mass, com, inertia tensor about the COM)``, all in the link frame.
    """
    mass = sp.Symbol(f'm{index}', positive=True)
    com = sp.Matrix(sp.symbols(f'com{index}x com{index}y com{index}z', real=True))
    ixx, ixy, ixz, iyy, iyz, izz = sp.symbols(
        f'I{index}xx I{index}xy I{index}xz I{index}yy I{index}yz I{index}zz', real=True)
    tensor = sp.Matrix([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    return mass, com, tensor


def main() -> int:
    """
    Derive, print and verify the dynamics.

    :return: Process exit code (0 if every closed form matches).
    """
    d1, t2, t3 = sp.symbols('d1 theta2 theta3', real=True)
    v = sp.Matrix(sp.symbols('v0 v1 v2', real=True))
    q = sp.Matrix([d1, t2, t3])
    l1, l2 = sp.symbols('l1 l2', positive=True)
    gravity = sp.Matrix(sp.symbols('gx gy gz', real=True))
    links = [link_symbols(i) for i in (1, 2, 3)]

    # Frame origins and orientations of link1, link2, link3 in base_link.
    p2 = sp.Matrix([0, 0, d1 + l1])
    origins = [sp.Matrix([0, 0, d1]), p2, p2 + rot_x(t2) * sp.Matrix([0, 0, l2])]
    rotations = [sp.eye(3), rot_x(t2), rot_x(t2) * rot_y(t3)]
    # Angular velocities expressed in each link frame.
    omegas = [sp.zeros(3, 1), sp.Matrix([v[1], 0, 0]),
              rot_y(t3).T * sp.Matrix([v[1], 0, 0]) + sp.Matrix([0, v[2], 0])]

    kinetic = sp.Integer(0)
    potential = sp.Integer(0)
    for (mass, com, tensor), origin, rotation, omega in zip(links, origins, rotations, omegas,
                                                            strict=True):
        com_world = origin + rotation * com
        com_velocity = com_world.jacobian(q) * v
        kinetic += (mass * com_velocity.dot(com_velocity) + omega.dot(tensor * omega)) / 2
        potential += -mass * gravity.dot(com_world)

    mass_matrix = sp.hessian(kinetic, v).applyfunc(sp.expand)
    gravity_vector = sp.Matrix([potential]).jacobian(q).T.applyfunc(sp.expand)
    coriolis = sp.zeros(NUM_JOINTS, NUM_JOINTS)
    for i in range(NUM_JOINTS):
        for j in range(NUM_JOINTS):
            coriolis[i, j] = sum(
                (sp.diff(mass_matrix[i, j], q[k]) + sp.diff(mass_matrix[i, k], q[j])
                 - sp.diff(mass_matrix[j, k], q[i])) * v[k] / 2 for k in range(NUM_JOINTS))

    # Grouped closed forms exactly as coded in robot.py.
    (m1, c1, _), (m2, c2, i2), (m3, c3, i3) = links
    a, b, c = c3
    s2, co2, s3, co3 = sp.sin(t2), sp.cos(t2), sp.sin(t3), sp.cos(t3)
    k = m3 * (a * co3 + c * s3)
    h = m3 * (c * co3 - a * s3)
    a_const = m2 * c2[1] + m3 * b
    b_const = m2 * c2[2] + m3 * l2
    k0 = i2[0, 0] + i3[2, 2] + m2 * (c2[1] ** 2 + c2[2] ** 2) + m3 * (a ** 2 + b ** 2 + l2 ** 2)
    k1 = i3[0, 0] - i3[2, 2] + m3 * (c ** 2 - a ** 2)
    k2 = 2 * m3 * c * l2
    k3 = 2 * (i3[0, 2] - m3 * a * c)
    k4 = -2 * m3 * a * l2
    e = i3[0, 1] - m3 * a * b
    f = i3[1, 2] - m3 * b * c
    m01 = a_const * co2 - (b_const + h) * s2
    m02 = -k * co2
    m11 = k0 + co3 * (k1 * co3 + k2) + s3 * (k3 * co3 + k4)
    m12 = e * co3 + f * s3
    m22 = i3[1, 1] + m3 * (a ** 2 + c ** 2)
    closed_m = sp.Matrix([[m1 + m2 + m3, m01, m02], [m01, m11, m12], [m02, m12, m22]])
    p_term = -a_const * s2 - (b_const + h) * co2
    q_term = k * s2
    s_term = -h * co2
    u_term = s3 * (-2 * k1 * co3 - k2) + k3 * (co3 ** 2 - s3 ** 2) + k4 * co3
    w_term = f * co3 - e * s3
    closed_c = sp.Matrix([
        [0, p_term * v[1] + q_term * v[2], q_term * v[1] + s_term * v[2]],
        [0, u_term * v[2] / 2, u_term * v[1] / 2 + w_term * v[2]],
        [0, -u_term * v[1] / 2, 0]])
    gx, gy, gz = gravity
    z_moment = b_const + h
    closed_g = sp.Matrix([
        -gz * (m1 + m2 + m3),
        s2 * (gy * a_const + gz * z_moment) + co2 * (gy * z_moment - gz * a_const),
        k * (gz * co2 - gy * s2) - gx * h])
    moment_x = m1 * c1[0] + m2 * c2[0] + k
    moment_y = m1 * c1[1] + co2 * a_const - s2 * z_moment
    moment_z = (m1 + m2 + m3) * d1 + m1 * c1[2] + (m2 + m3) * l1 + s2 * a_const + co2 * z_moment
    closed_v = -(gx * moment_x + gy * moment_y + gz * moment_z)

    mass_rate = sp.zeros(NUM_JOINTS, NUM_JOINTS)
    for i in range(NUM_JOINTS):
        mass_rate += sp.diff(mass_matrix, q[i]) * v[i]
    skew = mass_rate - 2 * coriolis

    checks = {
        'M': closed_m - mass_matrix,
        'C': closed_c - coriolis,
        'g': closed_g - gravity_vector,
        'V': sp.Matrix([closed_v - potential]),
        'dM/dt - 2C skew': skew + skew.T,
    }
    ok = True
    for name, residual in checks.items():
        simplified = residual.applyfunc(lambda x: sp.simplify(sp.expand(x)))
        zero = simplified == sp.zeros(*residual.shape)
        print(f'{name:>16}: {"identical" if zero else "MISMATCH"}')
        ok = ok and zero

    print()
    for i in range(NUM_JOINTS):
        for j in range(i, NUM_JOINTS):
            print(f'M[{i}, {j}] = {sp.simplify(mass_matrix[i, j])}')
    for i in range(NUM_JOINTS):
        print(f'g[{i}] = {sp.simplify(gravity_vector[i])}')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
