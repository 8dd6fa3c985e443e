"""Real-world conditions: sensing noise, broadcasts with loss and delay, wind and gusts.

Every random draw is the counter-based hash of (seed, stream, step, UAV id) that
``taichi_swarm.rng`` computes on the host (SplitMix64's finaliser), turned into
normals by Box-Muller, so a run is the same for any thread count.

Per step and slot (:func:`broadcast`): the sensing noise e (white, or an
Ornstein-Uhlenbeck process e <- a e + sqrt(1 - a^2) sigma N(0, 1), a =
exp(-dt / tau)) gives the sensed state s = (x + e_x, v + e_v); the broadcast
is lost with probability p_loss, else it replaces the held one h (the last
broadcast that got through, the same for every receiver); h goes into a ring of
``delay + 1`` steps, and the view the controller uses is h as it was ``delay``
steps ago, with its age. :func:`delay_centroids` gives a level-m centroid an
extra ``m * lag_per_level`` steps of age through a ring per level.
:func:`wind_drag` adds ``drag (w + g - v)`` to the force, g each UAV's gust (an
Ornstein-Uhlenbeck process, :func:`gust_update`).
"""

import taichi as ti

M1 = 0xBF58476D1CE4E5B9
M2 = 0x94D049BB133111EB
GOLDEN = 0x9E3779B97F4A7C15
TWO_PI = 6.283185307179586


@ti.func
def mix64(z):
    z = (z ^ (z >> ti.u64(30))) * ti.u64(M1)
    z = (z ^ (z >> ti.u64(27))) * ti.u64(M2)
    return z ^ (z >> ti.u64(31))


@ti.func
def uniform01(key: ti.u64, index) -> ti.f64:
    """Uniform on [0, 1) from the top 53 bits of hash(key, index) (``rng.uniform``)."""
    h = mix64(key ^ mix64(ti.cast(index, ti.u64) + ti.u64(GOLDEN)))
    return ti.cast(h >> ti.u64(11), ti.f64) * (1.0 / 9007199254740992.0)


@ti.func
def normal2(key: ti.u64, step: ti.i64, uid: ti.i32):
    """Two independent standard normals for (step, UAV id): Box-Muller of the uniforms at
    indices ``step * 2^33 + 2 uid`` and ``+ 1`` (``rng.normal_pair``)."""
    base = step * ti.i64(8589934592) + ti.cast(uid, ti.i64) * 2
    u1 = uniform01(key, base)
    u2 = uniform01(key, base + 1)
    rad = ti.sqrt(-2.0 * ti.log(1.0 - u1))
    return ti.Vector([rad * ti.cos(TWO_PI * u2), rad * ti.sin(TWO_PI * u2)])


@ti.kernel
def fill_rings(sw: ti.template(), rf: ti.template(), n: ti.i32, depth: ti.i32):
    """Start: every slot has always broadcast its true state (no noise yet, age 0)."""
    for i in range(n):
        rf.held_x[i] = sw.x[i]
        rf.held_v[i] = sw.v[i]
        rf.held_age[i] = 0
        rf.x_hat[i] = sw.x[i]
        rf.v_hat[i] = sw.v[i]
        rf.age[i] = 0
        rf.ex[i] = ti.Vector([0.0, 0.0])
        rf.ev[i] = ti.Vector([0.0, 0.0])
        rf.gust[i] = ti.Vector([0.0, 0.0])
        for q in range(depth):
            rf.ring_x[q, i] = sw.x[i]
            rf.ring_v[q, i] = sw.v[i]
            rf.ring_age[q, i] = 0


@ti.kernel
def broadcast(sw: ti.template(), rf: ti.template(), n: ti.i32, step: ti.i64,
              key_x: ti.u64, key_v: ti.u64, key_loss: ti.u64, sigma: float, sigma_v: float,
              a: float, p_loss: float, depth: ti.i32):
    """Sense, broadcast (maybe lost) and receive, for slots 0..n-1; the view of slot i is
    ``rf.x_hat[i]``, ``rf.v_hat[i]``, its age in steps ``rf.age[i]`` (see the module)."""
    b = ti.sqrt(ti.max(1.0 - a * a, 0.0))
    for i in range(n):
        uid = rf.ids[i]
        ex = rf.ex[i]
        ev = rf.ev[i]
        if sigma > 0:
            ex = a * ex + (b * sigma) * ti.cast(normal2(key_x, step, uid), float)
        if sigma_v > 0:
            ev = a * ev + (b * sigma_v) * ti.cast(normal2(key_v, step, uid), float)
        rf.ex[i] = ex
        rf.ev[i] = ev
        age = rf.held_age[i] + 1
        lost = 0
        if p_loss > 0:
            lost = ti.cast(uniform01(key_loss, step * ti.i64(4294967296) + uid) < p_loss, ti.i32)
        if lost == 0:
            rf.held_x[i] = sw.x[i] + ex
            rf.held_v[i] = sw.v[i] + ev
            age = 0
        rf.held_age[i] = age
        w = ti.cast(step % depth, ti.i32)
        rf.ring_x[w, i] = rf.held_x[i]
        rf.ring_v[w, i] = rf.held_v[i]
        rf.ring_age[w, i] = age
        r = ti.cast((step + 1) % depth, ti.i32)       # depth - 1 steps ago: the delay
        rf.x_hat[i] = rf.ring_x[r, i]
        rf.v_hat[i] = rf.ring_v[r, i]
        rf.age[i] = rf.ring_age[r, i] + depth - 1


@ti.kernel
def delay_centroids(gr: ti.template(), rf: ti.template(), lo: ti.i32, hi: ti.i32,
                    step: ti.i64, first: ti.i32):
    """Replace the centroid ``gr.X`` of every node lo..hi-1 (levels 1..L-1) by its value
    ``level * lag_per_level`` steps ago (``rf.c_base`` / ``rf.c_depth`` per level: the
    node's ring); first = 1: fill the rings with the current centroids."""
    for k in range(lo, hi):
        m = gr.level[k]
        depth = rf.c_depth[m]
        if depth > 1:
            base = rf.c_base[m] + (k - rf.c_first[m]) * depth
            if first == 1:
                for q in range(depth):
                    rf.c_ring[base + q] = gr.X[k]
            rf.c_ring[base + ti.cast(step % depth, ti.i32)] = gr.X[k]
            gr.X[k] = rf.c_ring[base + ti.cast((step + 1) % depth, ti.i32)]


@ti.kernel
def damp_estimate(sw: ti.template(), rf: ti.template(), n: ti.i32, k1: float):
    """The controller damps the velocity it knows: f += k1 (v - v_hat), so that the
    integration's -k1 v becomes -k1 v_hat."""
    for i in range(n):
        sw.f[i] += k1 * (sw.v[i] - rf.v_hat[i])


@ti.kernel
def gust_update(rf: ti.template(), n: ti.i32, step: ti.i64, key_g: ti.u64, g_sigma: float,
                g_a: float):
    """One step of every slot's gust, an Ornstein-Uhlenbeck process per axis."""
    b = ti.sqrt(ti.max(1.0 - g_a * g_a, 0.0))
    for i in range(n):
        rf.gust[i] = g_a * rf.gust[i] + (b * g_sigma) * ti.cast(
            normal2(key_g, step, rf.ids[i]), float)


@ti.kernel
def wind_drag(sw: ti.template(), rf: ti.template(), n: ti.i32, wx: float, wy: float,
              drag: float):
    """f += drag (w + g - v) for slots 0..n-1, g the slot's gust."""
    for i in range(n):
        air = ti.Vector([wx, wy]) + rf.gust[i]
        sw.f[i] += drag * (air - sw.v[i])


@ti.kernel
def view_stats(sw: ti.template(), rf: ti.template(), n_active: ti.i32,
               out: ti.types.ndarray()):
    """out[0] = sum of the view's ages [steps], out[1] = sum of |x_hat - x| [m] over the
    active slots (sums of integers and of float64 in a fixed order per block)."""
    B = 1024
    nb = (n_active + B - 1) // B
    for b in range(nb):
        s_age = ti.cast(0, ti.i64)
        s_err = ti.cast(0.0, ti.f64)
        for i in range(b * B, ti.min(n_active, (b + 1) * B)):
            s_age += rf.age[i]
            s_err += ti.cast((rf.x_hat[i] - sw.x[i]).norm(), ti.f64)
        rf.part[b, 0] = ti.cast(s_age, ti.f64)
        rf.part[b, 1] = s_err
    for q in range(2):
        out[q] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        for b in range(nb):
            out[0] += rf.part[b, 0]
            out[1] += rf.part[b, 1]


@ti.kernel
def keep_forces(sw: ti.template(), rf: ti.template(), n: ti.i32, restore: ti.i32):
    """Copy sw.f into rf.f_keep (restore = 0) or back (restore = 1)."""
    for i in range(n):
        if restore == 1:
            sw.f[i] = rf.f_keep[i]
        else:
            rf.f_keep[i] = sw.f[i]
