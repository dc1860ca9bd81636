/* A C host of dstyle-vk: creates its own Vulkan instance (validation on) and device,
 * asks the engine what to enable, hands the device over, runs the demo job at a tiny
 * size, and consumes the result on the GPU: the engine copies the stylised SH into the
 * host's buffer and the host's own vkQueueSubmit2 waits on the engine's timeline
 * semaphore before the host reads it. Then the same job with an output folder is
 * cancelled (it checkpoints), resumed by a new job from the checkpoint on disk (as a
 * requeued farm task would) and found finished by a third; the cancelled job itself,
 * run again, continues from the state it kept in memory.
 *
 * Build: cc -std=c11 demo.c -Iinclude -Ltarget/debug -ldstyle -lvulkan -lm
 * Run:   ./demo [WORK_DIR]   (the output folder goes to WORK_DIR/run; default: .)
 * (capi/tests/capi.rs builds and runs it on lavapipe). */
#include "dstyle.h"

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

static int validation_errors = 0;

static VKAPI_ATTR VkBool32 VKAPI_CALL on_message(VkDebugUtilsMessageSeverityFlagBitsEXT severity,
                                                 VkDebugUtilsMessageTypeFlagsEXT types,
                                                 const VkDebugUtilsMessengerCallbackDataEXT *data, void *user) {
    (void)types;
    (void)user;
    if (severity & VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT) {
        validation_errors++;
        fprintf(stderr, "[validation error] %s\n", data->pMessage);
    }
    return VK_FALSE;
}

#define CHECK_VK(call)                                                            \
    do {                                                                          \
        VkResult r_ = (call);                                                     \
        if (r_ != VK_SUCCESS) {                                                   \
            fprintf(stderr, "%s:%d: %s failed: %d\n", __FILE__, __LINE__, #call, r_); \
            exit(1);                                                              \
        }                                                                         \
    } while (0)

#define CHECK_DS(call)                                                                     \
    do {                                                                                   \
        DstyleStatus s_ = (call);                                                          \
        if (s_ != DSTYLE_OK) {                                                             \
            fprintf(stderr, "%s:%d: %s: status %d: %s\n", __FILE__, __LINE__, #call, s_,   \
                    dstyle_last_error());                                                  \
            exit(1);                                                                       \
        }                                                                                  \
    } while (0)

/* The host's queue lock: the host and the engine submit to the same queue. */
static pthread_mutex_t queue_mutex = PTHREAD_MUTEX_INITIALIZER;
static int engine_submits = 0;
static void queue_lock(void *user) {
    (void)user;
    pthread_mutex_lock(&queue_mutex);
    engine_submits++;
}
static void queue_unlock(void *user) {
    (void)user;
    pthread_mutex_unlock(&queue_mutex);
}

/* What the progress callback saw, and when it cancels. */
typedef struct {
    uint32_t cancel_at; /* cancel after this iteration (0: never) */
    uint32_t calls;
    uint32_t started_from;
    uint32_t checkpoints;
} Watch;

static int32_t on_progress(const DstyleProgress *p, void *user) {
    Watch *w = user;
    w->calls++;
    if (strcmp(p->phase, "iterate") == 0) {
        printf("iteration %u/%u loss %.6f\n", p->done, p->total, p->loss);
    } else if (strcmp(p->phase, "start") == 0) {
        w->started_from = p->done;
        printf("start at iteration %u of %u\n", p->done, p->total);
    } else if (strcmp(p->phase, "checkpoint") == 0) {
        w->checkpoints++;
        printf("checkpoint of %u iterations in %s\n", p->done, p->path);
    } else {
        printf("%s %s %u/%u\n", p->phase, p->stage ? p->stage : "", p->done, p->total);
    }
    fflush(stdout);
    /* Non-zero cancels: the job finishes the iteration in flight and checkpoints. */
    return w->cancel_at && strcmp(p->phase, "iterate") == 0 && p->done >= w->cancel_at;
}

static int file_exists(const char *dir, const char *name) {
    char path[4096];
    struct stat st;
    snprintf(path, sizeof path, "%s/%s", dir, name);
    return stat(path, &st) == 0;
}

static uint32_t find_memory(VkPhysicalDevice pd, uint32_t bits, VkMemoryPropertyFlags flags) {
    VkPhysicalDeviceMemoryProperties mp;
    vkGetPhysicalDeviceMemoryProperties(pd, &mp);
    for (uint32_t i = 0; i < mp.memoryTypeCount; i++)
        if ((bits & (1u << i)) && (mp.memoryTypes[i].propertyFlags & flags) == flags) return i;
    fprintf(stderr, "no memory type\n");
    exit(1);
}

int main(int argc, char **argv) {
    const char *work = argc > 1 ? argv[1] : ".";
    /* 1. The host's instance, with the validation layer and a messenger. */
    VkApplicationInfo app = {.sType = VK_STRUCTURE_TYPE_APPLICATION_INFO, .pApplicationName = "dstyle C host",
                             .apiVersion = VK_API_VERSION_1_3};
    const char *layers[] = {"VK_LAYER_KHRONOS_validation"};
    const char *inst_exts[] = {VK_EXT_DEBUG_UTILS_EXTENSION_NAME};
    VkInstanceCreateInfo ici = {.sType = VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO, .pApplicationInfo = &app,
                                .enabledLayerCount = 1, .ppEnabledLayerNames = layers,
                                .enabledExtensionCount = 1, .ppEnabledExtensionNames = inst_exts};
    VkInstance instance;
    CHECK_VK(vkCreateInstance(&ici, NULL, &instance));
    PFN_vkCreateDebugUtilsMessengerEXT create_messenger =
        (PFN_vkCreateDebugUtilsMessengerEXT)vkGetInstanceProcAddr(instance, "vkCreateDebugUtilsMessengerEXT");
    PFN_vkDestroyDebugUtilsMessengerEXT destroy_messenger =
        (PFN_vkDestroyDebugUtilsMessengerEXT)vkGetInstanceProcAddr(instance, "vkDestroyDebugUtilsMessengerEXT");
    VkDebugUtilsMessengerCreateInfoEXT mci = {
        .sType = VK_STRUCTURE_TYPE_DEBUG_UTILS_MESSENGER_CREATE_INFO_EXT,
        .messageSeverity = VK_DEBUG_UTILS_MESSAGE_SEVERITY_ERROR_BIT_EXT | VK_DEBUG_UTILS_MESSAGE_SEVERITY_WARNING_BIT_EXT,
        .messageType = VK_DEBUG_UTILS_MESSAGE_TYPE_VALIDATION_BIT_EXT | VK_DEBUG_UTILS_MESSAGE_TYPE_GENERAL_BIT_EXT,
        .pfnUserCallback = on_message};
    VkDebugUtilsMessengerEXT messenger;
    CHECK_VK(create_messenger(instance, &mci, NULL, &messenger));

    uint32_t count = 1;
    VkPhysicalDevice pd;
    VkResult er = vkEnumeratePhysicalDevices(instance, &count, &pd);
    if ((er != VK_SUCCESS && er != VK_INCOMPLETE) || count == 0) {
        fprintf(stderr, "no Vulkan device\n");
        return 1;
    }

    /* 2. What the engine needs from this device. */
    DstyleRequirements req;
    CHECK_DS(dstyle_device_requirements(vkGetInstanceProcAddr, instance, pd, &req));
    if (req.missing_required_features) {
        fprintf(stderr, "device unusable: %s\n", dstyle_last_error());
        return 1;
    }
    uint32_t features = req.required_features |
                        (req.optional_features & (DSTYLE_FEATURE_STORAGE_BUFFER_16BIT | DSTYLE_FEATURE_SHADER_FLOAT16 |
                                                  DSTYLE_FEATURE_SUBGROUP_SIZE_CONTROL | DSTYLE_FEATURE_COMPUTE_FULL_SUBGROUPS));
    const char *dev_exts[DSTYLE_MAX_EXTENSIONS];
    uint32_t n_exts = 0;
    for (uint32_t i = 0; i < req.extension_count; i++) {
        /* The float-atomic and cooperative-matrix extensions need feature structs this
         * small host does not chain; it enables the interop ones. */
        if (strcmp(req.extensions[i], "VK_EXT_shader_atomic_float") && strcmp(req.extensions[i], "VK_KHR_cooperative_matrix"))
            dev_exts[n_exts++] = req.extensions[i];
    }

    /* 3. The host's device, with exactly that enabled. */
    uint32_t nq = 0;
    vkGetPhysicalDeviceQueueFamilyProperties(pd, &nq, NULL);
    VkQueueFamilyProperties qf[16];
    if (nq > 16) nq = 16;
    vkGetPhysicalDeviceQueueFamilyProperties(pd, &nq, qf);
    uint32_t family = UINT32_MAX;
    for (uint32_t i = 0; i < nq && family == UINT32_MAX; i++)
        if (qf[i].queueFlags & VK_QUEUE_COMPUTE_BIT) family = i;
    float prio = 1.0f;
    VkDeviceQueueCreateInfo qci = {.sType = VK_STRUCTURE_TYPE_DEVICE_QUEUE_CREATE_INFO, .queueFamilyIndex = family,
                                   .queueCount = 1, .pQueuePriorities = &prio};
    VkPhysicalDeviceVulkan13Features f13 = {.sType = VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_3_FEATURES,
                                            .synchronization2 = VK_TRUE,
                                            .subgroupSizeControl = (features & DSTYLE_FEATURE_SUBGROUP_SIZE_CONTROL) != 0,
                                            .computeFullSubgroups = (features & DSTYLE_FEATURE_COMPUTE_FULL_SUBGROUPS) != 0};
    VkPhysicalDeviceVulkan12Features f12 = {.sType = VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_2_FEATURES, .pNext = &f13,
                                            .timelineSemaphore = VK_TRUE,
                                            .shaderFloat16 = (features & DSTYLE_FEATURE_SHADER_FLOAT16) != 0};
    VkPhysicalDeviceVulkan11Features f11 = {.sType = VK_STRUCTURE_TYPE_PHYSICAL_DEVICE_VULKAN_1_1_FEATURES, .pNext = &f12,
                                            .storageBuffer16BitAccess = (features & DSTYLE_FEATURE_STORAGE_BUFFER_16BIT) != 0};
    VkPhysicalDeviceFeatures base = {.shaderInt64 = VK_TRUE};
    VkDeviceCreateInfo dci = {.sType = VK_STRUCTURE_TYPE_DEVICE_CREATE_INFO, .pNext = &f11, .queueCreateInfoCount = 1,
                              .pQueueCreateInfos = &qci, .enabledExtensionCount = n_exts,
                              .ppEnabledExtensionNames = dev_exts, .pEnabledFeatures = &base};
    VkDevice device;
    CHECK_VK(vkCreateDevice(pd, &dci, NULL, &device));
    VkQueue queue;
    vkGetDeviceQueue(device, family, 0, &queue);

    /* 4. Hand it over. */
    DstyleHostDevice host = {.get_instance_proc_addr = vkGetInstanceProcAddr, .instance = instance,
                             .physical_device = pd, .device = device, .queue_family_index = family, .queue = queue,
                             .api_version = VK_API_VERSION_1_3, .enabled_extensions = dev_exts,
                             .enabled_extension_count = n_exts, .enabled_features = features,
                             .queue_lock = queue_lock, .queue_unlock = queue_unlock, .queue_lock_user = NULL};
    DstyleEngine *engine = dstyle_engine_create(&host);
    if (!engine) {
        fprintf(stderr, "dstyle_engine_create: %s\n", dstyle_last_error());
        return 1;
    }
    printf("engine created (dstyle %s, %u extension(s) enabled)\n", dstyle_version(), n_exts);

    /* A bad job is refused with a message. */
    DstyleModel *model = dstyle_model_load(engine, NULL, 7); /* NULL: the small random demo model */
    if (!model) {
        fprintf(stderr, "dstyle_model_load: %s\n", dstyle_last_error());
        return 1;
    }
    DstyleJobConfig cfg = dstyle_job_config_default();
    cfg.size = 64;
    cfg.views = 99;
    if (dstyle_job_create_demo(model, 3000, 8, 96, &cfg) != NULL || strstr(dstyle_last_error(), "99 views") == NULL) {
        fprintf(stderr, "a job with 99 views of 8 cameras must be refused (last error: %s)\n", dstyle_last_error());
        return 1;
    }
    printf("refused: %s\n", dstyle_last_error());

    /* 5. The demo job at a tiny size (4 cameras of 96², 2 views of 64² per iteration), in
     * memory (no output folder). */
    cfg.views = 2;
    cfg.iterations = 3;
    cfg.seed = 7;
    DstyleJob *job = dstyle_job_create_demo(model, 3000, 4, 96, &cfg);
    if (!job) {
        fprintf(stderr, "dstyle_job_create_demo: %s\n", dstyle_last_error());
        return 1;
    }
    Watch watch = {0};
    CHECK_DS(dstyle_job_run(job, on_progress, &watch));
    printf("job done: %u iterations, %d engine submits through the host's queue lock\n", dstyle_job_iterations_done(job),
           engine_submits);

    uint64_t n = dstyle_job_sh_count(job);
    float *sh = malloc(n * sizeof(float));
    CHECK_DS(dstyle_job_read_sh(job, sh, n));
    for (uint64_t i = 0; i < n; i++)
        if (!isfinite(sh[i])) {
            fprintf(stderr, "non-finite SH at %llu\n", (unsigned long long)i);
            return 1;
        }

    /* 6. The result on the GPU: the engine copies into the host's buffer; the host's own
     * submit waits on the engine's timeline; then the host reads its buffer. */
    VkDeviceSize bytes = n * sizeof(float);
    VkBufferCreateInfo bci = {.sType = VK_STRUCTURE_TYPE_BUFFER_CREATE_INFO, .size = bytes,
                              .usage = VK_BUFFER_USAGE_TRANSFER_DST_BIT, .sharingMode = VK_SHARING_MODE_EXCLUSIVE};
    VkBuffer hbuf;
    CHECK_VK(vkCreateBuffer(device, &bci, NULL, &hbuf));
    VkMemoryRequirements mr;
    vkGetBufferMemoryRequirements(device, hbuf, &mr);
    VkMemoryAllocateInfo mai = {.sType = VK_STRUCTURE_TYPE_MEMORY_ALLOCATE_INFO, .allocationSize = mr.size,
                                .memoryTypeIndex = find_memory(pd, mr.memoryTypeBits,
                                                               VK_MEMORY_PROPERTY_HOST_VISIBLE_BIT | VK_MEMORY_PROPERTY_HOST_COHERENT_BIT)};
    VkDeviceMemory hmem;
    CHECK_VK(vkAllocateMemory(device, &mai, NULL, &hmem));
    CHECK_VK(vkBindBufferMemory(device, hbuf, hmem, 0));
    float *mapped;
    CHECK_VK(vkMapMemory(device, hmem, 0, bytes, 0, (void **)&mapped));
    for (uint64_t i = 0; i < n; i++) mapped[i] = NAN;

    uint64_t copy_value = 0;
    CHECK_DS(dstyle_job_copy_sh_to_buffer(job, hbuf, 0, bytes, &copy_value));
    VkSemaphore timeline;
    uint64_t last = 0;
    CHECK_DS(dstyle_engine_timeline(engine, &timeline, &last));
    VkFenceCreateInfo fci = {.sType = VK_STRUCTURE_TYPE_FENCE_CREATE_INFO};
    VkFence fence;
    CHECK_VK(vkCreateFence(device, &fci, NULL, &fence));
    VkSemaphoreSubmitInfo wait = {.sType = VK_STRUCTURE_TYPE_SEMAPHORE_SUBMIT_INFO, .semaphore = timeline,
                                  .value = copy_value, .stageMask = VK_PIPELINE_STAGE_2_ALL_COMMANDS_BIT};
    VkSubmitInfo2 si = {.sType = VK_STRUCTURE_TYPE_SUBMIT_INFO_2, .waitSemaphoreInfoCount = 1, .pWaitSemaphoreInfos = &wait};
    pthread_mutex_lock(&queue_mutex);
    CHECK_VK(vkQueueSubmit2(queue, 1, &si, fence));
    pthread_mutex_unlock(&queue_mutex);
    CHECK_VK(vkWaitForFences(device, 1, &fence, VK_TRUE, 60ull * 1000 * 1000 * 1000));
    if (memcmp(mapped, sh, bytes) != 0) {
        fprintf(stderr, "the host buffer does not hold the stylised SH after the wait\n");
        return 1;
    }
    printf("host submit waited on the engine timeline (value %llu of %llu): %llu SH floats match\n",
           (unsigned long long)copy_value, (unsigned long long)last, (unsigned long long)n);

    /* 7. A render of the stylised scene, and the SH as external memory. */
    uint32_t w = 0, h = 0;
    CHECK_DS(dstyle_job_render(job, 0, NULL, 0, &w, &h));
    uint8_t *rgb = malloc((size_t)w * h * 3);
    CHECK_DS(dstyle_job_render(job, 0, rgb, (uint64_t)w * h * 3, &w, &h));
    uint64_t lit = 0;
    for (size_t i = 0; i < (size_t)w * h * 3; i++) lit += rgb[i] > 0;
    printf("render 0: %ux%u, %llu non-zero bytes\n", w, h, (unsigned long long)lit);
    if (lit == 0) {
        fprintf(stderr, "the render is black\n");
        return 1;
    }
    DstyleExportedMemory exported;
    if (dstyle_job_export_sh(job, &exported) == DSTYLE_OK) {
        printf("exported SH: fd %d, %llu bytes (memory type %u)\n", exported.fd, (unsigned long long)exported.bytes,
               exported.memory_type_index);
        close(exported.fd);
    } else {
        printf("no export: %s\n", dstyle_last_error());
    }

    /* 8. Checkpoint and resume through the C API. The same job, writing an output
     * folder, is cancelled after its first iteration: it finishes the one in flight,
     * writes WORK_DIR/run/checkpoint/ and returns DSTYLE_CANCELLED. */
    char out_dir[4096];
    snprintf(out_dir, sizeof out_dir, "%s/run", work);
    DstyleJobConfig fcfg = cfg;
    fcfg.out_dir = out_dir;
    fcfg.checkpoint_every = 0; /* only when cancelled (and once before the outputs) */
    fcfg.resume = DSTYLE_RESUME_NONE;
    DstyleJob *first = dstyle_job_create_demo(model, 3000, 4, 96, &fcfg);
    if (!first) {
        fprintf(stderr, "dstyle_job_create_demo: %s\n", dstyle_last_error());
        return 1;
    }
    Watch w1 = {.cancel_at = 1};
    DstyleStatus s1 = dstyle_job_run(first, on_progress, &w1);
    uint32_t stopped_at = dstyle_job_iterations_done(first);
    if (s1 != DSTYLE_CANCELLED || stopped_at == 0 || stopped_at >= cfg.iterations || w1.checkpoints != 1 ||
        !file_exists(out_dir, "checkpoint/state.safetensors") || file_exists(out_dir, "run.json")) {
        fprintf(stderr, "the cancelled job: status %d (%s), %u iterations, %u checkpoint(s)\n", s1, dstyle_last_error(),
                stopped_at, w1.checkpoints);
        return 1;
    }
    printf("cancelled at iteration %u of %u: checkpoint in %s/checkpoint\n", stopped_at, cfg.iterations, out_dir);

    /* A new job (a requeued farm task) with DSTYLE_RESUME_AUTO continues from the
     * checkpoint and ends bit-identical to the uninterrupted job of step 5. */
    fcfg.resume = DSTYLE_RESUME_AUTO;
    DstyleJob *resumed = dstyle_job_create_demo(model, 3000, 4, 96, &fcfg);
    if (!resumed) {
        fprintf(stderr, "dstyle_job_create_demo: %s\n", dstyle_last_error());
        return 1;
    }
    Watch w2 = {0};
    CHECK_DS(dstyle_job_run(resumed, on_progress, &w2));
    float *sh2 = malloc(n * sizeof(float));
    CHECK_DS(dstyle_job_read_sh(resumed, sh2, n));
    if (w2.started_from != stopped_at || dstyle_job_iterations_done(resumed) != cfg.iterations ||
        !file_exists(out_dir, "run.json") || !file_exists(out_dir, "point_cloud.ply") ||
        file_exists(out_dir, "checkpoint/state.safetensors") || memcmp(sh2, sh, bytes) != 0) {
        fprintf(stderr, "the resumed job: started at %u, %u iterations, SH %s the uninterrupted job's\n", w2.started_from,
                dstyle_job_iterations_done(resumed), memcmp(sh2, sh, bytes) ? "differ from" : "equal");
        return 1;
    }
    printf("resumed from the checkpoint at iteration %u: run.json written, SH bit-identical to the uninterrupted job\n",
           w2.started_from);
    dstyle_job_destroy(resumed);

    /* A third finds the finished folder: nothing runs, the results come from it. */
    DstyleJob *again = dstyle_job_create_demo(model, 3000, 4, 96, &fcfg);
    if (!again) {
        fprintf(stderr, "dstyle_job_create_demo: %s\n", dstyle_last_error());
        return 1;
    }
    Watch w3 = {0};
    CHECK_DS(dstyle_job_run(again, on_progress, &w3));
    memset(sh2, 0, bytes);
    CHECK_DS(dstyle_job_read_sh(again, sh2, n));
    if (w3.calls != 0 || memcmp(sh2, sh, bytes) != 0) {
        fprintf(stderr, "the finished folder was run again (%u progress calls) or its SH differ\n", w3.calls);
        return 1;
    }
    printf("finished folder found: nothing ran, its SH read back\n");
    dstyle_job_destroy(again);

    /* The cancelled first job kept its state in memory: a cancel while no run is going
     * on stops its next run at once, and the run after that continues from where it
     * stopped (and writes the folder's outputs again). */
    dstyle_job_cancel(first);
    Watch w4 = {0};
    DstyleStatus s4 = dstyle_job_run(first, on_progress, &w4);
    if (s4 != DSTYLE_CANCELLED || w4.calls != 0 || dstyle_job_iterations_done(first) != stopped_at) {
        fprintf(stderr, "a cancel between runs: status %d, %u progress calls (%s)\n", s4, w4.calls, dstyle_last_error());
        return 1;
    }
    Watch w5 = {0};
    CHECK_DS(dstyle_job_run(first, on_progress, &w5));
    memset(sh2, 0, bytes);
    CHECK_DS(dstyle_job_read_sh(first, sh2, n));
    if (w5.started_from != stopped_at || dstyle_job_iterations_done(first) != cfg.iterations || memcmp(sh2, sh, bytes) != 0) {
        fprintf(stderr, "the continued job: started at %u, %u iterations, SH %s\n", w5.started_from,
                dstyle_job_iterations_done(first), memcmp(sh2, sh, bytes) ? "differ" : "equal");
        return 1;
    }
    printf("the first job continued in memory from iteration %u: SH bit-identical to the uninterrupted job\n",
           w5.started_from);
    dstyle_job_destroy(first);
    free(sh2);

    /* 9. Tear down: the engine's objects first, then the host's. */
    dstyle_job_destroy(job);
    dstyle_model_destroy(model);
    dstyle_engine_destroy(engine);
    CHECK_VK(vkDeviceWaitIdle(device));
    vkDestroyFence(device, fence, NULL);
    vkUnmapMemory(device, hmem);
    vkDestroyBuffer(device, hbuf, NULL);
    vkFreeMemory(device, hmem, NULL);
    vkDestroyDevice(device, NULL);
    destroy_messenger(instance, messenger, NULL);
    vkDestroyInstance(instance, NULL);
    free(rgb);
    free(sh);
    printf("validation errors: %d\n", validation_errors);
    return validation_errors ? 1 : 0;
}
