/* The compiled step loop of the batched fast path (legibility.engines.compiled).
 *
 * C cannot call Python, so this file does not call legibility.rule: it trains
 * each session of a batch to its last episode with the rule's very
 * expressions, in the same order - rule.step_reward, rule.shaped_reward,
 * rule.q_update, observers.running_sums and inference.prefix_legibility
 * (Q-OBS-L), and under policy shaping rule.boltzmann_policy, advise_policy,
 * draw_action and policy_label - as the step-by-step learner (legibility.learner.StepLearner) and
 * the numpy lockstep engine (legibility.engines.lockstep), so all three agree
 * bit for bit (tests/test_learner.py::test_batched_and_step_learners_agree_bit_for_bit).
 * Every draw is SplitMix64 of (key, episode, step), as legibility.randomness.step_bits;
 * the build turns off floating-point contraction (no fused multiply-add) so
 * that each product and sum is rounded as numpy rounds it.
 *
 * stretch() is the same step for one StepLearner (legibility.learner._advance_compiled):
 * the steps a per-cell observer answers between two that people judge, an
 * episode's stretch a call, appended to the learner's own trajectory list.
 *
 * Sessions are independent, so the loop runs one session at a time (its
 * Q-table stays in cache) and releases the GIL: Python runs chunks of a batch
 * on several threads. The arrays are laid out by the Python wrapper
 * (legibility.engines.compiled.train_compiled); this file checks every size and
 * index again and refuses an inconsistent layout with a ValueError naming it
 * (never a NULL without an exception, never a read or write out of bounds).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#define N_ACTIONS 4

/* The columns of the per-session arrays, each list written once: the enums
 * index them here, and the module exports their names (INT_COLUMNS, ...) so
 * that the Python wrapper fills them by name. */
#define INT_COLUMNS(X)                                                                              \
    X(I_OFFSET, "offset") X(I_START, "start") X(I_TARGET, "target") X(I_EPISODES, "episodes")     \
    X(I_MAX_STEPS, "max_steps") X(I_OBSERVER, "observer") X(I_TABLE, "table")                      \
    X(I_TRAJECTORY, "trajectory") X(I_TRAJECTORY_END, "trajectory_end") X(I_SHAPING, "shaping")
#define FLOAT_COLUMNS(X)                                                                            \
    X(F_ALPHA, "alpha") X(F_GAMMA, "gamma") X(F_BETA, "beta") X(F_R_GOAL, "reward_goal")            \
    X(F_R_STEP, "reward_step") X(F_R_REVISIT, "reward_revisit") X(F_TEMPERATURE, "temperature")         \
    X(F_CONSISTENCY, "consistency")
#define UINT_COLUMNS(X) X(U_KEY, "key") X(U_EXPLORE_AT, "explore_at")
#define AS_ENUM(name, text) name,
#define AS_NAME(name, text) text,
enum { INT_COLUMNS(AS_ENUM) N_INT };
enum { FLOAT_COLUMNS(AS_ENUM) N_FLOAT };
enum { UINT_COLUMNS(AS_ENUM) N_UINT };
static const char *const int_names[] = {INT_COLUMNS(AS_NAME)};
static const char *const float_names[] = {FLOAT_COLUMNS(AS_NAME)};
static const char *const uint_names[] = {UINT_COLUMNS(AS_NAME)};

/* Observer kinds (the "observer" column): O-hat read from a per-cell table, or the prefix's legibility. */
enum { OBSERVER_CELL_TABLE = 0, OBSERVER_LEGIBILITY = 1 };
/* Shaped rewards (the "shaping" column), in the order of legibility.parameters.SHAPINGS. */
enum { SHAPING_PAPER = 0, SHAPING_COST = 1, SHAPING_POTENTIAL = 2, SHAPING_POLICY = 3 };

static inline uint64_t step_bits(uint64_t key, int64_t episode, int64_t step) {
    uint64_t z = key + ((((uint64_t)episode) << 32) | (uint64_t)step) * 0x9E3779B97F4A7C15ULL;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

/* np.maximum / rule.maximum_one: the first if larger (or NaN), else the second. */
static inline double maximum_one(double a, double b) { return (a > b || a != a) ? a : b; }

/* The first maximal action, as rule.first_argmax_one (its comparisons: a NaN decides as there). */
static inline int first_argmax(const double *row) {
    const int low = row[1] > row[0] ? 1 : 0;
    const int high = row[3] > row[2] ? 3 : 2;
    return maximum_one(row[2], row[3]) > maximum_one(row[0], row[1]) ? high : low;
}

/* The epsilon-greedy draw of a step's bits: randomness.explore_and_action_one, else first_argmax. */
static inline int epsilon_greedy(uint64_t bits, uint64_t explore_at, const double *here) {
    return (bits >> 11) < explore_at ? (int)(bits & (N_ACTIONS - 1)) : first_argmax(here);
}

/* rule.step_reward_one */
static inline double step_reward(int terminated, int revisit, double r_goal, double r_step, double r_revisit) {
    return terminated ? r_goal : (revisit ? r_revisit : r_step);
}

/* rule.shaped_reward_one of the two forms that read O-hat alone: the paper's and the cost. */
static inline double o_hat_shaped(int64_t shaping, double reward, double o_hat, double beta) {
    return shaping == SHAPING_PAPER ? reward + beta * o_hat : reward - beta * (1.0 - o_hat);
}

/* rule.q_update_one of a grid's four actions, in place on the row ``here``. */
static inline void q_update(double *here, int action, const double *there, double shaped, int terminated,
                            double alpha, double gamma) {
    const double next_max = maximum_one(maximum_one(there[0], there[1]), maximum_one(there[2], there[3]));
    const double target_value = terminated ? shaped : shaped + gamma * next_max;
    const double old = here[action];
    here[action] = old + alpha * (target_value - old);
}

/* ---- policy shaping (Advise): legibility.rule's boltzmann_policy_one, advise_policy_one,
 * draw_action_one and policy_label_one, expression for expression. */

/* rule.exp_nonpositive_one: e^z for z <= 0 from + and * and exact operations only. */
static const double EXP_COEFFICIENTS[12] = {1.0 / 39916800.0, 1.0 / 3628800.0, 1.0 / 362880.0, 1.0 / 40320.0,
                                            1.0 / 5040.0,     1.0 / 720.0,     1.0 / 120.0,    1.0 / 24.0,
                                            1.0 / 6.0,        0.5,             1.0,            1.0};
static inline double exp_nonpositive(double z) {
    if (z < -700.0) return 0.0;
    const double k = floor(z * 1.4426950408889634 + 0.5);
    const double r = (z - k * 6.93147180369123816490e-01) - k * 1.90821492927058770002e-10;
    double p = EXP_COEFFICIENTS[0];
    for (int i = 1; i < 12; i++) p = p * r + EXP_COEFFICIENTS[i];
    return ldexp(p, (int)k);
}

static inline double integer_power(double base, int64_t exponent) {
    double result = 1.0;
    while (exponent > 0) {
        if (exponent & 1) result = result * base;
        base = base * base;
        exponent >>= 1;
    }
    return result;
}

/* Advise's policy at a cell: Boltzmann over its Q-row times the feedback policy of its Delta-row,
 * normalised (rule.advise_policy_one(rule.boltzmann_policy_one(...), ...)), into out. */
static void advise_probabilities(const double *q, const int64_t *delta, double temperature, double consistency,
                                 double *out) {
    const double top = maximum_one(maximum_one(q[0], q[1]), maximum_one(q[2], q[3]));
    double own[N_ACTIONS], weights[N_ACTIONS];
    for (int a = 0; a < N_ACTIONS; a++) own[a] = exp_nonpositive((q[a] - top) / temperature);
    double total = ((own[0] + own[1]) + own[2]) + own[3];
    for (int a = 0; a < N_ACTIONS; a++) own[a] = own[a] / total;
    const double rho = (1.0 - consistency) / consistency;
    int64_t most = delta[0];
    for (int a = 1; a < N_ACTIONS; a++) most = delta[a] > most ? delta[a] : most;
    for (int a = 0; a < N_ACTIONS; a++) weights[a] = own[a] * integer_power(rho, most - delta[a]);
    total = ((weights[0] + weights[1]) + weights[2]) + weights[3];
    if (total == 0.0) {
        for (int a = 0; a < N_ACTIONS; a++) weights[a] = own[a];
        total = ((weights[0] + weights[1]) + weights[2]) + weights[3];
    }
    for (int a = 0; a < N_ACTIONS; a++) out[a] = weights[a] / total;
}

/* The action drawn (rule.draw_action_one): the first whose cumulative probability exceeds u. */
static int advise_action(const double *q, const int64_t *delta, double temperature, double consistency, double u) {
    double policy[N_ACTIONS];
    advise_probabilities(q, delta, temperature, consistency, policy);
    double cumulative = 0.0;
    int last = 0;
    for (int a = 0; a < N_ACTIONS; a++) {
        cumulative = cumulative + policy[a];
        if (u < cumulative) return a;
        if (policy[a] > 0.0) last = a;
    }
    return last;
}

#define LABEL_TIE 1e-12

typedef struct {
    const int64_t *transitions; /* [cells, 4], local next cell */
    const double *p_target;     /* [cells] */
    const double *tables;       /* [tables, cells] */
    Py_ssize_t n_cells;
} Tables;

/* Train one session; returns its number of agent steps, or -1 when its trajectory slice is too short. */
static int64_t train_session(const Tables *t, const int64_t *iv, const double *fv, const uint64_t *uv,
                             double *q, int64_t *delta, int64_t *lengths, int64_t *trajectory,
                             const int64_t *trajectory_end, int64_t *stamp) {
    const int64_t offset = iv[I_OFFSET], start = iv[I_START], target = iv[I_TARGET];
    const int64_t episodes = iv[I_EPISODES], max_steps = iv[I_MAX_STEPS];
    const int legibility_observer = iv[I_OBSERVER] == OBSERVER_LEGIBILITY;
    const int64_t shaping = iv[I_SHAPING];
    const double *cell_table = t->tables + iv[I_TABLE] * t->n_cells + offset;
    const int64_t *transitions = t->transitions + offset * N_ACTIONS;
    const double *p_target = t->p_target + offset;
    const double alpha = fv[F_ALPHA], gamma = fv[F_GAMMA], beta = fv[F_BETA];
    const double r_goal = fv[F_R_GOAL], r_step = fv[F_R_STEP], r_revisit = fv[F_R_REVISIT];
    const uint64_t key = uv[U_KEY], explore_at = uv[U_EXPLORE_AT];
    const double temperature = fv[F_TEMPERATURE], consistency = fv[F_CONSISTENCY];
    /* Observer.label_feedback: a per-cell observer's table; Q-OBS-L's P(g* | prefix) */
    const double *label_table = legibility_observer ? p_target : cell_table;
    int64_t total = 0;

    for (int64_t episode = 0; episode < episodes; episode++) {
        /* stamp[c] == episode + 1 marks c as visited in this episode: no clearing between episodes. */
        const int64_t mark = episode + 1;
        int64_t pos = start, step = 0;
        double p_sum = p_target[start], kp_sum = 0.0;
        stamp[start] = mark;
        if (trajectory) {
            if (trajectory == trajectory_end) return -1;
            *trajectory++ = start;
        }
        for (;;) {
            const uint64_t bits = step_bits(key, episode, step);
            double *here = q + pos * N_ACTIONS;
            int action;
            if (shaping == SHAPING_POLICY)
                action = advise_action(here, delta + pos * N_ACTIONS, temperature, consistency,
                                       (double)(bits >> 11) * 0x1p-53);
            else
                action = epsilon_greedy(bits, explore_at, here);
            const int64_t nxt = transitions[pos * N_ACTIONS + action];
            const int terminated = nxt == target;
            const double reward = step_reward(terminated, stamp[nxt] == mark, r_goal, r_step, r_revisit);
            const int64_t k = step + 1;
            const double p = p_target[nxt];
            p_sum += p; /* legibility.observers.running_sums */
            kp_sum += (double)k * p;
            double o_hat;
            if (legibility_observer) {
                /* legibility.inference.prefix_legibility */
                const double kf = (double)k;
                o_hat = (kf * p_sum - kp_sum) / (kf * (kf + 1.0) / 2.0);
            } else {
                o_hat = cell_table[nxt];
            }
            /* legibility.rule.shaped_reward, expression for expression */
            double shaped;
            if (shaping == SHAPING_PAPER || shaping == SHAPING_COST) {
                shaped = o_hat_shaped(shaping, reward, o_hat, beta);
            } else if (shaping == SHAPING_POTENTIAL) { /* Phi(s) = beta * table[s], Phi(target) = 0 */
                const double phi_next = terminated ? 0.0 : beta * o_hat;
                shaped = reward + (gamma * phi_next - beta * cell_table[pos]);
            } else { /* policy: the reward stays r; the label (rule.policy_label_one) goes to Delta */
                shaped = reward + 0.0;
                const double after = label_table[nxt], before = label_table[pos];
                delta[pos * N_ACTIONS + action] += (after > before + LABEL_TIE) - (after < before - LABEL_TIE);
            }
            q_update(here, action, q + nxt * N_ACTIONS, shaped, terminated, alpha, gamma);
            stamp[nxt] = mark;
            if (trajectory) {
                if (trajectory == trajectory_end) return -1;
                *trajectory++ = nxt;
            }
            pos = nxt;
            step = k;
            if (terminated || k >= max_steps) break;
        }
        lengths[episode] = step;
        total += step;
    }
    return total;
}

static int check_size(const Py_buffer *buffer, Py_ssize_t items, Py_ssize_t item_size, const char *name) {
    if (buffer->len != items * item_size) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", name, buffer->len, items * item_size);
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(train_doc,
             "train(ints, floats, uints, transitions, p_target, tables, q, delta, lengths, trajectories, "
             "width, max_episodes) -> agent steps\n\n"
             "Train every session of the batch in place (see legibility.engines.compiled.train_compiled).");

static PyObject *train(PyObject *self, PyObject *args) {
    Py_buffer ints, floats, uints, transitions, p_target, tables, q, delta, lengths, trajectories;
    Py_ssize_t width, max_episodes;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*w*w*w*w*nn", &ints, &floats, &uints, &transitions, &p_target,
                          &tables, &q, &delta, &lengths, &trajectories, &width, &max_episodes))
        return NULL;
    PyObject *result = NULL;
    int64_t *stamp = NULL;
    const Py_ssize_t n = ints.len / (Py_ssize_t)(N_INT * sizeof(int64_t));
    const Py_ssize_t n_cells = p_target.len / (Py_ssize_t)sizeof(double);
    const int record = trajectories.len > 0;
    const int labelled = delta.len > 0; /* a Delta-table per session: some session is policy-shaped */
    /* Every early exit below sets an exception: returning NULL without one is a SystemError. */
    if (width < 1 || max_episodes < 0) {
        PyErr_Format(PyExc_ValueError, "width: %zd and max_episodes: %zd, expected width >= 1 and max_episodes >= 0",
                     width, max_episodes);
        goto done;
    }
    if (n_cells == 0) {
        PyErr_SetString(PyExc_ValueError, "p_target: no cells");
        goto done;
    }
    if (tables.len == 0 || tables.len % (n_cells * (Py_ssize_t)sizeof(double)) != 0) {
        PyErr_Format(PyExc_ValueError, "tables: %zd bytes, not a positive multiple of n_cells (%zd) doubles",
                     tables.len, n_cells);
        goto done;
    }
    if (!check_size(&ints, n * N_INT, sizeof(int64_t), "ints") ||
        !check_size(&floats, n * N_FLOAT, sizeof(double), "floats") ||
        !check_size(&uints, n * N_UINT, sizeof(uint64_t), "uints") ||
        !check_size(&transitions, n_cells * N_ACTIONS, sizeof(int64_t), "transitions") ||
        !check_size(&q, n * width * N_ACTIONS, sizeof(double), "q") ||
        (labelled && !check_size(&delta, n * width * N_ACTIONS, sizeof(int64_t), "delta")) ||
        !check_size(&lengths, n * max_episodes, sizeof(int64_t), "lengths"))
        goto done;
    const Py_ssize_t n_tables = tables.len / (n_cells * (Py_ssize_t)sizeof(double));
    const int64_t *iv = ints.buf;
    for (Py_ssize_t b = 0; b < n; b++) {
        const int64_t *row = iv + b * N_INT;
        if (row[I_OFFSET] < 0 || row[I_START] < 0 || row[I_START] >= width || row[I_TARGET] < 0 ||
            row[I_TARGET] >= width || row[I_OFFSET] + row[I_START] >= n_cells ||
            row[I_OFFSET] + row[I_TARGET] >= n_cells || row[I_EPISODES] < 0 || row[I_EPISODES] > max_episodes ||
            row[I_MAX_STEPS] < 1 || row[I_TABLE] < 0 || row[I_TABLE] >= n_tables || row[I_SHAPING] < 0 ||
            row[I_SHAPING] > SHAPING_POLICY || (row[I_SHAPING] == SHAPING_POLICY && !labelled) ||
            (row[I_SHAPING] == SHAPING_POTENTIAL && row[I_OBSERVER] == OBSERVER_LEGIBILITY) ||
            (record && (row[I_TRAJECTORY] < 0 || row[I_TRAJECTORY] > row[I_TRAJECTORY_END] ||
                        row[I_TRAJECTORY_END] > trajectories.len / (Py_ssize_t)sizeof(int64_t)))) {
            PyErr_Format(PyExc_ValueError, "session %zd: inconsistent layout", b);
            goto done;
        }
    }
    stamp = calloc((size_t)width, sizeof(int64_t));
    if (!stamp) {
        PyErr_NoMemory();
        goto done;
    }
    const Tables t = {transitions.buf, p_target.buf, tables.buf, n_cells};
    int64_t total = 0, steps = 0;
    Py_ssize_t b = 0;
    int64_t *const buffer = trajectories.buf;
    Py_BEGIN_ALLOW_THREADS;
    for (; b < n; b++) {
        const int64_t *row = iv + b * N_INT;
        for (Py_ssize_t c = 0; c < width; c++) stamp[c] = 0;
        steps = train_session(&t, row, (const double *)floats.buf + b * N_FLOAT,
                              (const uint64_t *)uints.buf + b * N_UINT, (double *)q.buf + b * width * N_ACTIONS,
                              labelled ? (int64_t *)delta.buf + b * width * N_ACTIONS : NULL,
                              (int64_t *)lengths.buf + b * max_episodes,
                              record ? buffer + row[I_TRAJECTORY] : NULL,
                              record ? buffer + row[I_TRAJECTORY_END] : NULL, stamp);
        if (steps < 0) break;
        total += steps;
    }
    Py_END_ALLOW_THREADS;
    if (steps < 0)
        PyErr_Format(PyExc_ValueError, "session %zd: trajectory slice too short", b);
    else
        result = PyLong_FromLongLong(total);
done:
    free(stamp);
    PyBuffer_Release(&ints);
    PyBuffer_Release(&floats);
    PyBuffer_Release(&uints);
    PyBuffer_Release(&transitions);
    PyBuffer_Release(&p_target);
    PyBuffer_Release(&tables);
    PyBuffer_Release(&q);
    PyBuffer_Release(&delta);
    PyBuffer_Release(&lengths);
    PyBuffer_Release(&trajectories);
    return result;
}

/* ---- one learner's stretch of model-answered steps (legibility.learner.StepLearner._advance) */

/* How a stretch ends: the proposed step goes to people (it stays pending), the episode ended
 * (entering the target, or max_steps), or the stretch took the steps it was allowed. */
enum { STRETCH_JUDGED = 0, STRETCH_TERMINATED = 1, STRETCH_TRUNCATED = 2, STRETCH_TAKEN = 3 };

PyDoc_STRVAR(stretch_doc,
             "stretch(q, transitions, table, p_target, goals, trajectory, o_hats, start, target, episode, "
             "action, next, max_steps, max_take, every_steps, judged_episode, max_snippet_cells, moved, key, "
             "explore_at, shaping, alpha, gamma, beta, reward_goal, reward_step, reward_revisit, p_sum, kp_sum)"
             " -> (outcome, action, next, p_sum, kp_sum, moved)\n\n"
             "One episode's steps of a learner that a per-cell observer answers, under the paper's or the cost "
             "shaping, in place: Q updated, each cell entered appended to trajectory and its O-hat to o_hats; "
             "until the proposed step is one people judge (every_steps > 0: a readable prefix of a judged "
             "step), the episode ends, or max_take steps (-1: no limit) are taken. The same expressions in "
             "the same order as StepLearner's scalar steps (legibility.learner._advance, rule.step_reward_one, "
             "shaped_reward_one, q_update_one, first_argmax_one, observers.running_sums, "
             "learner.is_readable_end, learner.JudgedSteps), held to them bit for bit by "
             "tests/core/test_fast_learner.py (finite values: a NaN's sign may differ). On an error the learner "
             "may be left mid-stretch: its caller discards it.");

static PyObject *stretch(PyObject *self, PyObject *args) {
    Py_buffer q, transitions, table, p_target, goals;
    PyObject *trajectory, *o_hats;
    Py_ssize_t start, target, action, next;
    long long episode, max_steps, max_take, every_steps, max_cells;
    int judged_episode, moved, shaping;
    unsigned long long key, explore_at;
    double alpha, gamma, beta, r_goal, r_step, r_revisit, p_sum, kp_sum;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*O!O!nnLnnLLLpLpKKidddddddd", &q, &transitions, &table, &p_target,
                          &goals, &PyList_Type, &trajectory, &PyList_Type, &o_hats, &start, &target, &episode,
                          &action, &next, &max_steps, &max_take, &every_steps, &judged_episode, &max_cells,
                          &moved, &key, &explore_at, &shaping, &alpha, &gamma, &beta, &r_goal, &r_step,
                          &r_revisit, &p_sum, &kp_sum))
        return NULL;
    PyObject *result = NULL;
    unsigned char *visited = NULL;
    const Py_ssize_t n_cells = p_target.len / (Py_ssize_t)sizeof(double);
    const Py_ssize_t length = PyList_GET_SIZE(trajectory);
    if (n_cells == 0) {
        PyErr_SetString(PyExc_ValueError, "p_target: no cells");
        goto done;
    }
    if (!check_size(&p_target, n_cells, sizeof(double), "p_target") ||
        !check_size(&q, n_cells * N_ACTIONS, sizeof(double), "q") ||
        !check_size(&transitions, n_cells * N_ACTIONS, sizeof(int64_t), "transitions") ||
        !check_size(&table, n_cells, sizeof(double), "table") || !check_size(&goals, n_cells, 1, "goals"))
        goto done;
    const char *wrong = NULL; /* the first argument out of its range, by name */
    if (start < 0 || start >= n_cells) wrong = "start: not a cell";
    else if (target < 0 || target >= n_cells) wrong = "target: not a cell";
    else if (episode < 0) wrong = "episode: negative";
    else if (max_steps < 1) wrong = "max_steps: below 1";
    else if (every_steps < 0) wrong = "every_steps: negative";
    else if (length < 1) wrong = "trajectory: empty";
    else if (shaping != SHAPING_PAPER && shaping != SHAPING_COST) wrong = "shaping: neither the paper's nor cost";
    else if (!((action == -1 && next == -1) || (action >= 0 && action < N_ACTIONS && next >= 0 && next < n_cells)))
        wrong = "action, next: neither both -1 nor an action and a cell";
    if (wrong) {
        PyErr_Format(PyExc_ValueError, "stretch: %s", wrong);
        goto done;
    }
    visited = calloc((size_t)n_cells, 1);
    if (!visited) {
        PyErr_NoMemory();
        goto done;
    }
    Py_ssize_t pos = 0;
    for (Py_ssize_t i = 0; i < length; i++) { /* the episode's cells so far: the revisits' set */
        pos = PyLong_AsSsize_t(PyList_GET_ITEM(trajectory, i));
        if (pos == -1 && PyErr_Occurred()) goto done;
        if (pos < 0 || pos >= n_cells) {
            PyErr_Format(PyExc_ValueError, "trajectory: cell %zd of %zd cells", pos, n_cells);
            goto done;
        }
        visited[pos] = 1;
    }
    double *qv = q.buf;
    const int64_t *moves = transitions.buf;
    const double *o_hat_of = table.buf, *p = p_target.buf;
    const unsigned char *goal = goals.buf;
    long long taken = 0, k = length; /* k: the cells of the trajectory, K + 1 */
    int outcome;
    for (;;) {
        if (max_take >= 0 && taken >= max_take) {
            outcome = STRETCH_TAKEN;
            break;
        }
        double *here = qv + pos * N_ACTIONS;
        if (next < 0) { /* StepLearner._choose */
            const uint64_t bits = step_bits(key, episode, k - 1);
            action = epsilon_greedy(bits, explore_at, here);
            next = moves[pos * N_ACTIONS + action];
            if (next < 0 || next >= n_cells) {
                PyErr_Format(PyExc_ValueError, "transitions: cell %zd of %zd cells", next, n_cells);
                goto done;
            }
        }
        /* JudgedSteps: is_readable_end(cells=K + 1 + 1, moved, last=next) and judges(episode, K + 1) */
        if (every_steps > 0 && judged_episode && k + 1 <= max_cells && (moved || next != start) && !goal[next] &&
            (k - 1) % every_steps == 0) {
            outcome = STRETCH_JUDGED;
            break;
        }
        const double o_hat = o_hat_of[next];
        const int terminated = next == target;
        const double reward = step_reward(terminated, visited[next], r_goal, r_step, r_revisit);
        q_update(here, (int)action, qv + next * N_ACTIONS, o_hat_shaped(shaping, reward, o_hat, beta), terminated,
                 alpha, gamma);
        p_sum = p_sum + p[next];
        kp_sum = kp_sum + (double)k * p[next];
        PyObject *cell = PyLong_FromSsize_t(next);
        if (!cell || PyList_Append(trajectory, cell) < 0) {
            Py_XDECREF(cell);
            goto done;
        }
        Py_DECREF(cell);
        PyObject *value = PyFloat_FromDouble(o_hat);
        if (!value || PyList_Append(o_hats, value) < 0) {
            Py_XDECREF(value);
            goto done;
        }
        Py_DECREF(value);
        visited[next] = 1;
        moved = moved || next != start;
        const int truncated = !terminated && k >= max_steps;
        pos = next;
        action = next = -1;
        taken++;
        k++;
        if (terminated || truncated) {
            outcome = terminated ? STRETCH_TERMINATED : STRETCH_TRUNCATED;
            break;
        }
    }
    result = Py_BuildValue("(innddi)", outcome, action, next, p_sum, kp_sum, moved);
done:
    free(visited);
    PyBuffer_Release(&q);
    PyBuffer_Release(&transitions);
    PyBuffer_Release(&table);
    PyBuffer_Release(&p_target);
    PyBuffer_Release(&goals);
    return result;
}

PyDoc_STRVAR(advise_doc,
             "advise(q0, q1, q2, q3, d0, d1, d2, d3, temperature, consistency) -> (p0, p1, p2, p3)\n\n"
             "The policy a policy-shaped session draws from at a cell of Q-row q and Delta-row d "
             "(what train uses; the tests hold it to legibility.rule bit for bit).");

static PyObject *advise(PyObject *self, PyObject *args) {
    double q[N_ACTIONS], temperature, consistency, out[N_ACTIONS];
    long long d[N_ACTIONS];
    (void)self;
    if (!PyArg_ParseTuple(args, "ddddLLLLdd", &q[0], &q[1], &q[2], &q[3], &d[0], &d[1], &d[2], &d[3],
                          &temperature, &consistency))
        return NULL;
    const int64_t delta[N_ACTIONS] = {d[0], d[1], d[2], d[3]};
    advise_probabilities(q, delta, temperature, consistency, out);
    return Py_BuildValue("(dddd)", out[0], out[1], out[2], out[3]);
}

static PyMethodDef methods[] = {
    {"train", train, METH_VARARGS, train_doc},
    {"advise", advise, METH_VARARGS, advise_doc},
    {"stretch", stretch, METH_VARARGS, stretch_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "legibility.engines._kernel",
    .m_doc = "The compiled step loop of the batched fast path.",
    .m_size = -1,
    .m_methods = methods,
};

static int add_names(PyObject *m, const char *attribute, const char *const *names, Py_ssize_t n) {
    PyObject *tuple = PyTuple_New(n);
    if (!tuple) return -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *name = PyUnicode_FromString(names[i]);
        if (!name) {
            Py_DECREF(tuple);
            return -1;
        }
        PyTuple_SET_ITEM(tuple, i, name);
    }
    if (PyModule_AddObject(m, attribute, tuple) < 0) {
        Py_DECREF(tuple);
        return -1;
    }
    return 0;
}

PyMODINIT_FUNC PyInit__kernel(void) {
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    if (add_names(m, "INT_COLUMNS", int_names, N_INT) < 0 ||
        add_names(m, "FLOAT_COLUMNS", float_names, N_FLOAT) < 0 ||
        add_names(m, "UINT_COLUMNS", uint_names, N_UINT) < 0 ||
        PyModule_AddIntConstant(m, "OBSERVER_CELL_TABLE", OBSERVER_CELL_TABLE) < 0 ||
        PyModule_AddIntConstant(m, "OBSERVER_LEGIBILITY", OBSERVER_LEGIBILITY) < 0 ||
        PyModule_AddIntConstant(m, "SHAPING_PAPER", SHAPING_PAPER) < 0 ||
        PyModule_AddIntConstant(m, "SHAPING_COST", SHAPING_COST) < 0 ||
        PyModule_AddIntConstant(m, "SHAPING_POTENTIAL", SHAPING_POTENTIAL) < 0 ||
        PyModule_AddIntConstant(m, "SHAPING_POLICY", SHAPING_POLICY) < 0 ||
        PyModule_AddIntConstant(m, "STRETCH_JUDGED", STRETCH_JUDGED) < 0 ||
        PyModule_AddIntConstant(m, "STRETCH_TERMINATED", STRETCH_TERMINATED) < 0 ||
        PyModule_AddIntConstant(m, "STRETCH_TRUNCATED", STRETCH_TRUNCATED) < 0 ||
        PyModule_AddIntConstant(m, "STRETCH_TAKEN", STRETCH_TAKEN) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
