/*
 * Tracks points through a folder of frames with the pointst3r C library, streaming: each frame
 * is decoded, pushed, and its points are printed as they become known.
 *
 *   track [--model DIR] [--precision fp32|fp16|int8] [--threads N] FRAMES_DIR QUERIES_CSV OUT_CSV
 *
 * FRAMES_DIR: JPEG/PNG frames, in file-name order. QUERIES_CSV: `t,x,y` rows (raster pixels of
 * the frames; a `t,x,y` header and `#` comments allowed), as `pointst3r track --queries`.
 * OUT_CSV: `query,t,x,y,visible,score` rows, as `pointst3r track --out tracks.csv` (floats
 * printed with 9 significant digits, which round-trip a float exactly).
 *
 * Build (from the repository root, after `cargo build --release -p pointst3r-capi`):
 *   cc -O2 -Icapi/include capi/examples/track.c target/release/libpointst3r_c.a \
 *      -lgcc_s -lutil -lrt -lpthread -lm -ldl -o track
 */
#include <dirent.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "pointst3r.h"

static int fail(const char *what, Pt3Status s) {
    fprintf(stderr, "track: %s failed (status %d): %s\n", what, s, pt3_last_error());
    return 1;
}

static int is_frame(const char *name) {
    const char *dot = strrchr(name, '.');
    return dot && (!strcasecmp(dot, ".jpg") || !strcasecmp(dot, ".jpeg") || !strcasecmp(dot, ".png"));
}

static int by_name(const void *a, const void *b) {
    return strcmp(*(char *const *)a, *(char *const *)b);
}

/* Frame file names of `dir`, sorted bytewise; returns the count (-1 on error). */
static long list_frames(const char *dir, char ***out) {
    DIR *d = opendir(dir);
    if (!d) {
        perror(dir);
        return -1;
    }
    long n = 0, cap = 64;
    char **names = malloc(cap * sizeof *names);
    struct dirent *e;
    while (names && (e = readdir(d))) {
        if (!is_frame(e->d_name)) continue;
        if (n == cap) {
            char **grown = realloc(names, (cap *= 2) * sizeof *names);
            if (!grown) break;
            names = grown;
        }
        names[n++] = strdup(e->d_name);
    }
    closedir(d);
    if (!names) return -1;
    qsort(names, n, sizeof *names, by_name);
    *out = names;
    return n;
}

/* Reads `t,x,y` rows; returns the number of queries (-1 on error). */
static long read_queries(const char *path, float **out) {
    FILE *f = fopen(path, "r");
    if (!f) {
        perror(path);
        return -1;
    }
    long n = 0, cap = 64, line_no = 0;
    float *q = malloc(cap * 3 * sizeof *q);
    char line[1024];
    while (q && fgets(line, sizeof line, f)) {
        line_no++;
        char *hash = strchr(line, '#');
        if (hash) *hash = '\0';
        char *p = line;
        while (*p == ' ' || *p == '\t') p++;
        if (*p == '\0' || *p == '\n' || *p == '\r') continue;
        if (n == 0 && !strncasecmp(p, "t,", 2)) continue; /* header */
        char *end;
        long t = strtol(p, &end, 10);
        if (end == p || *end != ',' || t < 0) goto bad;
        p = end + 1;
        float x = strtof(p, &end);
        if (end == p || *end != ',') goto bad;
        p = end + 1;
        float y = strtof(p, &end);
        if (end == p) goto bad;
        if (n == cap) {
            float *grown = realloc(q, (cap *= 2) * 3 * sizeof *q);
            if (!grown) break;
            q = grown;
        }
        q[3 * n] = (float)t;
        q[3 * n + 1] = x;
        q[3 * n + 2] = y;
        n++;
        continue;
    bad:
        fprintf(stderr, "%s: line %ld: expected t,x,y\n", path, line_no);
        fclose(f);
        free(q);
        return -1;
    }
    fclose(f);
    *out = q;
    return q ? n : -1;
}

int main(int argc, char **argv) {
    const char *model_dir = NULL, *precision = NULL;
    unsigned threads = 0;
    int i = 1;
    for (; i + 1 < argc && argv[i][0] == '-' && argv[i][1] == '-'; i += 2) {
        if (!strcmp(argv[i], "--model")) model_dir = argv[i + 1];
        else if (!strcmp(argv[i], "--precision")) precision = argv[i + 1];
        else if (!strcmp(argv[i], "--threads")) threads = (unsigned)atoi(argv[i + 1]);
        else break;
    }
    if (argc - i != 3) {
        fprintf(stderr,
                "usage: %s [--model DIR] [--precision fp32|fp16|int8] [--threads N] "
                "FRAMES_DIR QUERIES_CSV OUT_CSV\n",
                argv[0]);
        return 2;
    }
    const char *frames_dir = argv[i], *queries_csv = argv[i + 1], *out_csv = argv[i + 2];

    char **names = NULL;
    long n_frames = list_frames(frames_dir, &names);
    if (n_frames <= 0) {
        fprintf(stderr, "track: no .jpg/.jpeg/.png frames in %s\n", frames_dir);
        return 1;
    }
    float *queries = NULL;
    long n_queries = read_queries(queries_csv, &queries);
    if (n_queries <= 0) {
        fprintf(stderr, "track: no queries in %s\n", queries_csv);
        return 1;
    }

    Pt3Model *model = NULL;
    Pt3Status s = pt3_model_open(model_dir, precision, 0, &model);
    if (s != PT3_OK) return fail("pt3_model_open", s);
    uint32_t in_w = 0, in_h = 0;
    pt3_model_input_size(model, &in_w, &in_h);
    fprintf(stderr, "pointst3r %s, network input %ux%u, %ld frames, %ld queries\n", pt3_version(),
            in_w, in_h, n_frames, n_queries);

    Pt3Tracker *tracker = NULL;
    size_t frame_t = 0;
    char path[4096];
    int rc = 0;
    Pt3Point *points = calloc((size_t)n_queries, sizeof *points);
    for (long k = 0; k < n_frames && rc == 0; k++) {
        uint8_t *rgb = NULL;
        uint32_t w = 0, h = 0;
        snprintf(path, sizeof path, "%s/%s", frames_dir, names[k]);
        s = pt3_image_read(path, &rgb, &w, &h);
        if (s != PT3_OK) {
            rc = fail("pt3_image_read", s);
            break;
        }
        if (!tracker) {
            s = pt3_tracker_new(model, w, h, queries, (size_t)n_queries, threads, 0, &tracker);
            if (s != PT3_OK) rc = fail("pt3_tracker_new", s);
        }
        if (rc == 0) {
            s = pt3_tracker_push_frame(tracker, rgb, w, h, (size_t)w * 3, &frame_t);
            if (s != PT3_OK) rc = fail("pt3_tracker_push_frame", s);
        }
        pt3_image_free(rgb, w, h);
        if (rc == 0) {
            s = pt3_tracker_points(tracker, PT3_LATEST, points, (size_t)n_queries);
            if (s != PT3_OK) {
                rc = fail("pt3_tracker_points", s);
            } else {
                fprintf(stderr, "frame %zu: query 0 at (%.1f, %.1f)%s\n", frame_t, points[0].x,
                        points[0].y, points[0].visible ? "" : " occluded");
            }
        }
    }
    /* The model's memory is shared with the tracker, which stays usable after this. */
    pt3_model_free(model);

    if (rc == 0) {
        FILE *out = fopen(out_csv, "w");
        if (!out) {
            perror(out_csv);
            rc = 1;
        } else {
            /* Every frame's points are final now (tracking back happens as query frames arrive). */
            size_t frames = pt3_tracker_num_frames(tracker);
            Pt3Point *all = calloc(frames * (size_t)n_queries, sizeof *all);
            for (size_t t = 0; t < frames && rc == 0; t++) {
                s = pt3_tracker_points(tracker, t, all + t * (size_t)n_queries, (size_t)n_queries);
                if (s != PT3_OK) rc = fail("pt3_tracker_points", s);
            }
            fprintf(out, "query,t,x,y,visible,score\n");
            for (long q = 0; q < n_queries && rc == 0; q++)
                for (size_t t = 0; t < frames; t++) {
                    const Pt3Point *p = &all[t * (size_t)n_queries + (size_t)q];
                    fprintf(out, "%ld,%zu,%.9g,%.9g,%d,%.9g\n", q, t, p->x, p->y, p->visible,
                            p->score);
                }
            free(all);
            if (fclose(out) != 0) rc = 1;
        }
    }
    pt3_tracker_free(tracker);
    free(points);
    free(queries);
    for (long k = 0; k < n_frames; k++) free(names[k]);
    free(names);
    return rc;
}
