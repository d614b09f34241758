"""What the vehicle tests share: the centre of gravity for an arm pose, and the DCS slider position
that brings it back over the body origin (the paper's p_b = Σ m_i x_i / m_b)."""

import mujoco

BATTERY_MASS_KG = 0.525  # the paper's 4S battery, the DCS counterweight


def cog_x_at(w, shoulder, elbow):
    """CoG x (body frame, m; FLU and FRD agree on x) for an arm pose with the slider at 0, computed
    on a scratch copy of the data so the world itself is untouched."""
    m = w.model
    d = mujoco.MjData(m)
    d.qpos[:] = w.data.qpos
    for name, val in (("shoulder", shoulder), ("elbow", elbow), ("slider", 0.0)):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = val
    mujoco.mj_forward(m, d)
    b = w._body
    R = d.xmat[b].reshape(3, 3)
    return float((R.T @ (d.subtree_com[b] - d.xpos[b]))[0])


def dcs_slider_for(w, shoulder, elbow):
    """The slider position (m) that cancels the CoG shift of this arm pose."""
    return -cog_x_at(w, shoulder, elbow) * w.total_mass_kg / BATTERY_MASS_KG
