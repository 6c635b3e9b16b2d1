/*
 * ivmp.h - C API of ivmp: six surround cameras -> eleven BEV maps (now and 0.5 .. 5 s ahead)
 * -> a planned trajectory with the cost of each term (the explanation).
 *
 * Plain C99. Link with -livmp (libivmp.so / libivmp.a, built by `cargo build --release -p
 * ivmp-capi`); the static library also needs -lm -ldl -lpthread.
 *
 * Conventions
 *  - Every function except ivmp_last_error() and ivmp_version() returns an ivmp_status. On
 *    failure the status says what kind of failure and ivmp_last_error() says what exactly,
 *    naming the argument or field ("frame->image_len[3] (CAM_BACK) ...").
 *  - Output arguments are written only on success (ivmp_engine_create also sets *out to NULL
 *    on failure).
 *  - Buffers are owned by the caller and only borrowed for the duration of the call: ivmp keeps
 *    no pointer into them after it returns (a camera's last image is copied internally for the
 *    dropped-frame policy). The engine is owned by the library: create it with
 *    ivmp_engine_create and free it with ivmp_engine_destroy, exactly once.
 *  - Threads: an engine may be used from any thread (it may move between threads), but by one
 *    thread at a time; calls on one engine must not overlap. Different engines are
 *    independent. The last-error message is per thread.
 *  - Coordinates: metres, radians, seconds. The ego frame has x forward, y left, the origin at
 *    the rear axle; yaw and heading are counter-clockwise from x.
 */
#ifndef IVMP_H
#define IVMP_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The library version this header describes; ivmp_version() gives the linked library's. */
#define IVMP_VERSION "0.1.0"

/* Cameras per frame, in this order (the order of ivmp_frame.images). */
#define IVMP_CAMERAS 6
#define IVMP_CAM_FRONT 0
#define IVMP_CAM_FRONT_LEFT 1
#define IVMP_CAM_FRONT_RIGHT 2
#define IVMP_CAM_BACK 3
#define IVMP_CAM_BACK_LEFT 4
#define IVMP_CAM_BACK_RIGHT 5

/* States per planned trajectory, 0.5 s apart (the first is 0.5 s ahead). */
#define IVMP_PLAN_STEPS 10
/* Maps per step: now (t0) and the ten future steps of the plan. */
#define IVMP_MAP_STEPS 11
/* Channels per map cell: 2c = probability of class c (0 drivable, 1 lane divider, 2 vehicle,
 * 3 pedestrian), 2c + 1 = 1 - that probability. */
#define IVMP_MAP_CHANNELS 8

/* What a function returns. */
typedef enum ivmp_status {
    IVMP_OK = 0,
    /* A required pointer is NULL or misaligned, or the options are unusable (API misuse). */
    IVMP_ERR_INVALID_ARGUMENT = 1,
    /* The frame's content or a length was refused: wrong image size, too small a maps buffer,
     * a stamp that does not increase, a non-finite pose, an ego state outside its physical
     * range, a route with fewer than two points. The engine's state is unchanged; the next
     * good frame is processed normally. */
    IVMP_ERR_BAD_INPUT = 2,
    /* No adapter, no adapter matching ivmp_options.adapter, device creation failed, or the
     * device was lost / a readback failed during a step. After a step fails with it the
     * engine refuses frames until ivmp_engine_recover succeeds. */
    IVMP_ERR_GPU = 3,
    /* The weights file cannot be read or does not fit the network (schema, shapes, values). */
    IVMP_ERR_IO = 4,
    /* A bug: an internal inconsistency or a caught panic. After a panic the engine refuses
     * every call but ivmp_engine_destroy. */
    IVMP_ERR_INTERNAL = 5
} ivmp_status;

/* Why the safe stop was returned instead of the lowest-cost trajectory. */
typedef enum ivmp_fallback_code {
    IVMP_FALLBACK_NONE = 0,
    /* The maps hold non-finite values (ivmp_fallback.non_finite_count of them). */
    IVMP_FALLBACK_NON_FINITE_MAPS = 1,
    /* No sampled trajectory is feasible with a finite cost. */
    IVMP_FALLBACK_NO_FEASIBLE_SAMPLE = 2,
    /* Every selectable trajectory reads a vehicle / pedestrian probability >= p_block. */
    IVMP_FALLBACK_ALL_BLOCKED = 3,
    /* The best cost (best_cost) is above the configured ceiling (threshold). */
    IVMP_FALLBACK_COST_ABOVE_THRESHOLD = 4,
    /* Camera `camera` delivered no image for `frames` (>= 2) frames in a row. */
    IVMP_FALLBACK_CAMERA_DROPPED = 5
} ivmp_fallback_code;

/* An engine: the network, its temporal history and the planner on one GPU device. Opaque. */
typedef struct ivmp_engine ivmp_engine;

/* How to build an engine. */
typedef struct ivmp_options {
    /* Path of a .safetensors weights file (UTF-8 on non-Unix systems), or NULL for the
     * student network (IVMP-S) embedded in the library. */
    const char *weights_path;
    /* Size of the images passed to ivmp_engine_step (any size: the engine resizes on the GPU;
     * the embedded network's native size is 176 x 64). The camera rig is the nuScenes-like
     * one at this size: 1600 x 900 sensors resized to this width, cropped from the top. */
    uint32_t image_width;
    uint32_t image_height;
    /* Case-insensitive substring of the GPU adapter's name, or NULL for the IVMP_ADAPTER
     * environment variable / the first suitable adapter. */
    const char *adapter;
    /* Nonzero: time every GPU node (when the adapter has timestamp queries); the sum is in
     * ivmp_timing.profiled_gpu_ms. It splits the frame into one pass per node: slower. */
    int32_t profile;
} ivmp_options;

/* The ego pose in the world (any fixed frame). The engine holds it in single precision: keep
 * the world origin within a few km of the vehicle (a local map frame, not raw UTM). */
typedef struct ivmp_pose {
    double x;
    double y;
    double yaw;
} ivmp_pose;

/* The ego's motion now. */
typedef struct ivmp_motion {
    float curvature; /* 1/m, left positive, |curvature| <= 1 */
    float speed;     /* m/s along the heading, -10 .. 70 */
    float accel;     /* m/s^2, |accel| <= 20 */
} ivmp_motion;

/* The lane centre to follow. */
typedef struct ivmp_route {
    /* `points` (x, y) pairs in the ego frame, in driving order: 2 * points floats. At least 2
     * distinct points; spacing <= 2 m gives smooth headings and curvatures. */
    const float *xy;
    size_t points;
    float lane_width; /* m, > 0.5 */
    /* Same-direction lanes left / right of the route lane (lane-change targets). */
    uint32_t lanes_left;
    uint32_t lanes_right;
    /* Reference speed along the route (m/s, >= 0). */
    float speed;
} ivmp_route;

/* One frame of input. */
typedef struct ivmp_frame {
    /* RGB8 images, row-major, image_width * image_height * 3 bytes each, camera order
     * IVMP_CAM_FRONT .. IVMP_CAM_BACK_RIGHT. NULL (with length 0) = that camera dropped this
     * frame: the first drop reuses its last image, a second drop in a row returns the safe
     * stop with IVMP_FALLBACK_CAMERA_DROPPED. A camera with no earlier image cannot drop. */
    const uint8_t *images[IVMP_CAMERAS];
    size_t image_len[IVMP_CAMERAS];
    /* Seconds; must increase from frame to frame (call ivmp_engine_reset after a jump back).
     * The network was trained on frames 0.5 s apart. */
    double stamp;
    /* Pose in the world; a jump faster than 100 m/s between frames is refused (reset after a
     * relocalisation). */
    ivmp_pose ego_pose;
    /* Engine messages call this ego (ego.speed, ...). */
    ivmp_motion ego_motion;
    ivmp_route route;
} ivmp_frame;

/* One planned state, in the ego frame of the frame's stamp. */
typedef struct ivmp_state {
    float x;
    float y;
    float heading;
    float curvature;
    float speed;
    float accel;
} ivmp_state;

/* The explanation: each weighted term of the returned trajectory's cost (the safe stop's when a
 * fallback is set). */
typedef struct ivmp_cost_terms {
    float total;
    float vehicle;
    float pedestrian;
    float non_drivable;
    float route;
    float lane_change;
    float comfort_lon;
    float comfort_lat;
    float comfort_jerk;
    float comfort_curvature;
    /* Highest vehicle / pedestrian probability on the footprint (not a cost). */
    float max_obstacle_p;
    /* Nonzero: within the vehicle limits and finite. */
    int32_t feasible;
} ivmp_cost_terms;

/* The fallback and its numbers; fields that do not belong to `code` are 0. */
typedef struct ivmp_fallback {
    ivmp_fallback_code code;
    uint32_t non_finite_count; /* IVMP_FALLBACK_NON_FINITE_MAPS */
    float p_block;             /* IVMP_FALLBACK_ALL_BLOCKED */
    float best_cost;           /* IVMP_FALLBACK_COST_ABOVE_THRESHOLD: the best sample's */
    float threshold;           /* IVMP_FALLBACK_COST_ABOVE_THRESHOLD */
    uint32_t camera;           /* IVMP_FALLBACK_CAMERA_DROPPED: IVMP_CAM_* */
    uint32_t frames;           /* IVMP_FALLBACK_CAMERA_DROPPED: drops in a row */
} ivmp_fallback;

/* Host wall time of the step by phase, milliseconds. */
typedef struct ivmp_timing {
    double validate_ms;
    double upload_ms;
    double encode_ms;
    double gpu_ms;
    double readback_ms;
    double output_ms;
    double wall_ms;
    /* With ivmp_options.profile: the sum of the per-node GPU timestamps and their count. */
    double profiled_gpu_ms;
    uint32_t profiled_nodes;
} ivmp_timing;

/* What a step returns besides the maps. */
typedef struct ivmp_plan {
    /* What to drive: the lowest-cost trajectory, or the safe stop (decelerate to standstill
     * along the route) when fallback.code != IVMP_FALLBACK_NONE. */
    ivmp_state states[IVMP_PLAN_STEPS];
    ivmp_cost_terms explanation;
    ivmp_fallback fallback;
    /* Bit c set: camera c dropped this frame and its last image was used. */
    uint32_t reused_cameras;
    ivmp_timing timing;
} ivmp_plan;

/* Builds an engine (compiles the GPU kernels: a second or more). On success *out is a new
 * engine; on failure *out is NULL. */
ivmp_status ivmp_engine_create(const ivmp_options *options, ivmp_engine **out);

/* One frame through the network and the planner. Writes *out_plan and, when maps_out is not
 * NULL, the maps into maps_out[0 .. ivmp_engine_maps_len); maps_len is the capacity of
 * maps_out in floats and must be at least that (pass NULL and 0 to skip the copy).
 * The maps are row-major floats [IVMP_MAP_STEPS][X][Y][IVMP_MAP_CHANNELS], step k at
 * t0 + 0.5 k s, in the ego frame of this frame: row r is at x = x_max - (r + 0.5) * cell (row 0
 * at the front edge), column c at y = y_max - (c + 0.5) * cell (column 0 at the left edge);
 * the embedded network has X = Y = 128, cell = 0.5 m, x_max = y_max = 32 m.
 * Arguments and the frame are checked before anything runs: on a refusal nothing is written
 * and the engine's state is unchanged. */
ivmp_status ivmp_engine_step(ivmp_engine *engine, const ivmp_frame *frame, ivmp_plan *out_plan,
                             float *maps_out, size_t maps_len);

/* Writes into *out_len the floats ivmp_engine_step writes into maps_out: 11 * X * Y * 8
 * (11 * 128 * 128 * 8 = 1441792 for the embedded network). */
ivmp_status ivmp_engine_maps_len(const ivmp_engine *engine, size_t *out_len);

/* Scene cut or relocalisation: forgets the temporal history, the last stamp and pose and the
 * cameras' last images. */
ivmp_status ivmp_engine_reset(ivmp_engine *engine);

/* Rebuilds the device and the network after IVMP_ERR_GPU (or at any time); the history starts
 * again as after ivmp_engine_reset. */
ivmp_status ivmp_engine_recover(ivmp_engine *engine);

/* Frees the engine and its GPU resources. NULL is a no-op (IVMP_OK). */
ivmp_status ivmp_engine_destroy(ivmp_engine *engine);

/* The message of this thread's last call: empty after a success. Never NULL. Owned by the
 * library, valid until the next ivmp_* call on this thread (copy it to keep it). Neither this
 * function nor ivmp_version changes it. */
const char *ivmp_last_error(void);

/* The linked library's version, e.g. "0.1.0". Static storage. */
const char *ivmp_version(void);

#ifdef __cplusplus
}
#endif

#endif /* IVMP_H */
