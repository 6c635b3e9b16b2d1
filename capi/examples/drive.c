/*
 * drive.c - the ivmp C API end to end: an engine with the embedded weights at the network's
 * native image size (176 x 64), six frames of synthetic camera images (grey gradients), a
 * straight route ahead and a constant 8 m/s; prints each plan's last state and its fallback.
 *
 *   bash capi/run-example.sh     (builds the library, compiles and runs this)
 */
#include <stdio.h>
#include <stdlib.h>

#include "ivmp.h"

#define WIDTH 176
#define HEIGHT 64
#define FRAMES 6
#define ROUTE_POINTS 60

static const char *fallback_name(ivmp_fallback_code code) {
    switch (code) {
    case IVMP_FALLBACK_NONE: return "none";
    case IVMP_FALLBACK_NON_FINITE_MAPS: return "non-finite maps";
    case IVMP_FALLBACK_NO_FEASIBLE_SAMPLE: return "no feasible sample";
    case IVMP_FALLBACK_ALL_BLOCKED: return "all blocked";
    case IVMP_FALLBACK_COST_ABOVE_THRESHOLD: return "cost above threshold";
    case IVMP_FALLBACK_CAMERA_DROPPED: return "camera dropped";
    }
    return "?";
}

/* Prints the failed call and its message; returns nonzero when `s` is not IVMP_OK. */
static int failed(const char *what, ivmp_status s) {
    if (s == IVMP_OK) {
        return 0;
    }
    fprintf(stderr, "%s failed with status %d: %s\n", what, (int)s, ivmp_last_error());
    return 1;
}

int main(void) {
    static uint8_t images[IVMP_CAMERAS][WIDTH * HEIGHT * 3];
    float route[2 * ROUTE_POINTS];
    ivmp_options options;
    ivmp_engine *engine = NULL;
    size_t maps_len = 0;
    float *maps = NULL;
    int c, k, i, x, y, status = EXIT_FAILURE;

    printf("ivmp %s (header %s)\n", ivmp_version(), IVMP_VERSION);

    /* A vertical grey gradient per camera, a little brighter for each camera. */
    for (c = 0; c < IVMP_CAMERAS; c++) {
        for (y = 0; y < HEIGHT; y++) {
            for (x = 0; x < WIDTH; x++) {
                uint8_t v = (uint8_t)(40 + (150 * y) / HEIGHT + 10 * c);
                for (i = 0; i < 3; i++) {
                    images[c][3 * (y * WIDTH + x) + i] = v;
                }
            }
        }
    }
    /* A straight lane centre along +x, 2 m apart, from 10 m behind to 108 m ahead. */
    for (i = 0; i < ROUTE_POINTS; i++) {
        route[2 * i] = -10.0f + 2.0f * (float)i;
        route[2 * i + 1] = 0.0f;
    }

    options.weights_path = NULL; /* the embedded student */
    options.image_width = WIDTH;
    options.image_height = HEIGHT;
    options.adapter = NULL;
    options.profile = 0;
    if (failed("ivmp_engine_create", ivmp_engine_create(&options, &engine))) {
        return EXIT_FAILURE;
    }
    if (failed("ivmp_engine_maps_len", ivmp_engine_maps_len(engine, &maps_len))) {
        goto done;
    }
    maps = malloc(maps_len * sizeof *maps);
    if (maps == NULL) {
        fprintf(stderr, "out of memory for %zu map floats\n", maps_len);
        goto done;
    }
    printf("maps: %zu floats\n", maps_len);

    for (k = 0; k < FRAMES; k++) {
        ivmp_frame frame;
        ivmp_plan plan;
        const ivmp_state *last;
        for (c = 0; c < IVMP_CAMERAS; c++) {
            frame.images[c] = images[c];
            frame.image_len[c] = sizeof images[c];
        }
        frame.stamp = 0.5 * k;
        frame.ego_pose.x = 4.0 * k; /* 8 m/s for 0.5 s per frame */
        frame.ego_pose.y = 0.0;
        frame.ego_pose.yaw = 0.0;
        frame.ego_motion.curvature = 0.0f;
        frame.ego_motion.speed = 8.0f;
        frame.ego_motion.accel = 0.0f;
        frame.route.xy = route;
        frame.route.points = ROUTE_POINTS;
        frame.route.lane_width = 3.5f;
        frame.route.lanes_left = 0;
        frame.route.lanes_right = 0;
        frame.route.speed = 8.0f;
        if (failed("ivmp_engine_step", ivmp_engine_step(engine, &frame, &plan, maps, maps_len))) {
            goto done;
        }
        last = &plan.states[IVMP_PLAN_STEPS - 1];
        printf("frame %d: t+5s x=%.2f y=%.2f heading=%.3f speed=%.2f | cost %.2f | fallback %d (%s",
               k, last->x, last->y, last->heading, last->speed, plan.explanation.total,
               (int)plan.fallback.code, fallback_name(plan.fallback.code));
        if (plan.fallback.code == IVMP_FALLBACK_COST_ABOVE_THRESHOLD) {
            printf(": %.2f > %.2f", plan.fallback.best_cost, plan.fallback.threshold);
        }
        printf(") | %.0f ms\n", plan.timing.wall_ms);
    }
    if (failed("ivmp_engine_reset", ivmp_engine_reset(engine))) {
        goto done;
    }
    status = EXIT_SUCCESS;

done:
    free(maps);
    if (failed("ivmp_engine_destroy", ivmp_engine_destroy(engine))) {
        status = EXIT_FAILURE;
    }
    return status;
}
