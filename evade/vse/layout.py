"""Named layouts of the estimator's vectors (as robot_localization names its state indices).

State x (4.19)-(4.21), input u (4.22), measurement y (4.23)-(4.28), noise w (4.31) with the
random walks of the adaptation states (4.16)-(4.17), and z = [x, u], the variables the
Jacobians differentiate by. Every slice of these vectors in evade.vse uses these names.
"""

# state x = [v_x, v_y, psi', theta_Fx, theta_Fy] at CG, vehicle frame forward-left-up
X_VX, X_VY, X_YAW_RATE, X_THETA_FX, X_THETA_FY = range(5)
NX = 5
X_THETA = slice(X_THETA_FX, X_THETA_FY + 1)       # the adaptation states
N_THETA = 2                                      # theta_Fx, theta_Fy: index 0, 1 of theta/hold arrays

# input u = [delta, v^w_fl, v^w_fr, v^w_rl, v^w_rr, a_x, a_y]
U_STEER, U_WHEEL_FL, U_WHEEL_FR, U_WHEEL_RL, U_WHEEL_RR, U_AX, U_AY = range(7)
NU = 7
U_WHEELS = slice(U_WHEEL_FL, U_WHEEL_RR + 1)
U_ACCEL = slice(U_AX, U_AY + 1)

# measurement y = [a_x, a_y, psi', v_CG, theta_Fx, theta_Fy]: four from nav, two virtual
Y_AX, Y_AY, Y_YAW_RATE, Y_V_CG, Y_THETA_FX, Y_THETA_FY = range(6)
NY = 6
NY_NAV = 4                                       # the rows nav measures (4.23)-(4.26)

# noise w = [input noise on u (4.31), random walks of theta_Fx, theta_Fy (4.16)-(4.17)]
W_STEER, W_WHEEL_FL, W_WHEEL_FR, W_WHEEL_RL, W_WHEEL_RR, W_AX, W_AY, W_THETA_FX, W_THETA_FY = range(9)
NW = 9

# z = [x, u]: the Jacobians df/dz, dh/dz
Z_U = NX
VX, VY, YR, THX, THY = X_VX, X_VY, X_YAW_RATE, X_THETA_FX, X_THETA_FY
DEL, VW0, AX, AY = Z_U + U_STEER, Z_U + U_WHEEL_FL, Z_U + U_AX, Z_U + U_AY
NZ = NX + NU
Z_X = slice(0, NX)
Z_INPUTS = slice(Z_U, NZ)

# rows of the packed tyre parameters (evade.tyre.TyreParams.as_array), columns the wheels
TP_B_X, TP_C_X, TP_E_X, TP_B_Y, TP_C_Y, TP_E_Y = range(6)
