// SPDX-License-Identifier: GPL-3.0-or-later
//
// Flamenco job type "PBVR Render": every frame's repetitions are split into chunks,
// each rendered by one `blender-render` task (repetitions [K, K + N) of the seed's streams, written
// with the merge channels), and one merge task per frame, depending on that frame's chunks, merges
// them exactly into the frame's EXR (and PNG). See README "Rendering on many machines".
//
// Install: copy this file into the Flamenco Manager's `scripts/` folder (next to the manager's
// executable) and restart the manager. Workers need Blender with the PBVR extension installed and
// enabled, the .blend and its volume files on shared storage, and read/write access to the output.

const JOB_TYPE = {
    label: "PBVR Render",
    description: "Particle-based volume rendering: frames x repetition chunks, merged exactly per frame",
    settings: [
        { key: "frames", type: "string", required: true,
          eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          description: "Frame range to render. Examples: '47', '1-30', '3, 5-10, 47-327'" },
        { key: "repetitions", type: "int32", required: true, eval: "C.scene.pbvr.repetition_level",
          description: "Repetitions (Lr) of each frame, all chunks together" },
        { key: "chunk_repetitions", type: "int32", default: 16, propargs: { min: 1 },
          description: "Repetitions rendered by one task" },
        { key: "render_output_root", type: "string", subtype: "dir_path", required: true, visible: "submission",
          description: "Directory of the merged frames (pbvr_####.exr/.png); the parts go to its parts/ folder" },
        { key: "write_png", type: "bool", default: true, description: "Also write an 8-bit PNG per frame" },
        { key: "keep_parts", type: "bool", default: false, description: "Keep the part files after the merge" },
        { key: "addon_module", type: "string", default: "bl_ext.user_default.pbvr", visible: "submission",
          description: "Python module of the installed PBVR extension (bl_ext.<repository>.pbvr)" },
        { key: "blendfile", type: "string", required: true, description: "Path of the Blend file to render",
          visible: "web" },
    ]
};

function compileJob(job) {
    const settings = job.settings;
    const frames = parseFrames(String(settings.frames));
    const total = Number(settings.repetitions);
    const chunk = Number(settings.chunk_repetitions);
    if (!(total >= 1) || !(chunk >= 1)) {
        throw `repetitions (${settings.repetitions}) and chunk_repetitions (${settings.chunk_repetitions}) must be at least 1`;
    }
    const outDir = String(settings.render_output_root);
    const partsDir = path.join(outDir, "parts");
    for (const frame of frames) {
        const parts = [];
        const renderTasks = [];
        for (let first = 0; first < total; first += chunk) {
            const count = Math.min(chunk, total - first);
            const part = path.join(partsDir, `pbvr_${pad(frame)}_rep_${first}-${first + count}.exr`);
            parts.push(part);
            const task = author.Task(`pbvr-${frame}-rep-${first}-${first + count}`, "blender");
            task.addCommand(author.Command("blender-render", {
                exe: "{blender}",
                exeArgs: "{blenderArgs}",
                argsBefore: [],
                blendfile: settings.blendfile,
                args: ["--python-exit-code", "1", "--python-expr", pythonCall(settings.addon_module, "render_part",
                    `out=${py(part)}, first=${first}, repetitions=${count}, frame=${frame}`)],
            }));
            renderTasks.push(task);
            job.addTask(task);
        }
        const out = path.join(outDir, `pbvr_${pad(frame)}.exr`);
        const png = settings.write_png ? py(path.join(outDir, `pbvr_${pad(frame)}.png`)) : "None";
        const merge = author.Task(`pbvr-${frame}-merge`, "blender");
        merge.addCommand(author.Command("blender-render", {
            exe: "{blender}",
            exeArgs: "{blenderArgs}",
            argsBefore: [],
            blendfile: settings.blendfile,
            args: ["--python-exit-code", "1", "--python-expr", pythonCall(settings.addon_module, "merge_parts",
                `[${parts.map(py).join(", ")}], ${py(out)}, png=${png}, expect=(0, ${total}), ` +
                `remove=${settings.keep_parts ? "False" : "True"}`)],
        }));
        for (const t of renderTasks) {
            merge.addDependency(t);
        }
        job.addTask(merge);
    }
}

// "1-3, 5, 7-9" -> [1, 2, 3, 5, 7, 8, 9] (Blender's inclusive ranges, as Flamenco's frames setting)
function parseFrames(text) {
    const frames = [];
    for (const piece of text.split(",")) {
        const p = piece.trim();
        if (!p) continue;
        const m = p.match(/^(-?\d+)\s*(?:(?:-|\.\.)\s*(-?\d+))?$/);
        if (!m) throw `cannot read the frame range "${text}" at "${p}"`;
        const a = parseInt(m[1], 10), b = m[2] === undefined ? a : parseInt(m[2], 10);
        if (b < a) throw `frame range "${p}" ends before it starts`;
        for (let f = a; f <= b; f++) frames.push(f);
    }
    if (!frames.length) throw `no frames in "${text}"`;
    return frames;
}

function pad(frame) {
    return String(frame).padStart(4, "0");
}

// --python-exit-code 1: a Python error fails the task (Blender exits 0 after a failed --python-expr
// otherwise). A Python string literal (JSON's escapes are Python's).
function py(s) {
    return JSON.stringify(String(s));
}

function pythonCall(module, fn, args) {
    return `import importlib; importlib.import_module(${py(module + ".addon.render.parts")}).${fn}(${args})`;
}
