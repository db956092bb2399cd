"""Follow cmd_render's arguments through the calls that pass them on (run from the repository root).

    python3 bench/follow_arguments.py                      # the argument namespace from cmd_render
    python3 bench/follow_arguments.py args "addon.render.frame:render_scene:frame;..."  # other starts

From ``addon/cli/main.py:cmd_render(args)`` (or the MODULE:FUNCTION:PARAMS starts given), every call
that passes the carrier itself as an argument (a bare name: the namespace, a ``copy.copy`` of it, a
Frame, the ``options`` read from a Frame) is followed into the called function, resolved through
the module's relative imports (module attributes, imported names, a class's methods). A "stay" is
one function reached; a "climb" is a call from a module to one of a higher layer (core, scene,
render, ui, operators, registration, cli, in that order). Calls that pass only a value read from
the carrier (``args.input``, ``options.seed``) are not followed."""
import ast, os, sys
RANK = {"addon.core": 0, "addon.scene": 1, "addon.render": 2, "addon.ui": 3, "operators": 4,
        "addon.registration": 5, "addon.cli": 6}
def rank(mod):
    for k, v in RANK.items():
        if mod == k or mod.startswith(k + "."):
            return v
def modname(p):
    return p[:-3].replace("/", ".").removesuffix(".__init__")
MODS, FUNCS, IMPORTS = {}, {}, {}
for d in ["addon", "operators"]:
    for root, _, fs in os.walk(d):
        for f in fs:
            if f.endswith(".py"):
                p = os.path.join(root, f); m = modname(p)
                t = ast.parse(open(p).read()); MODS[m] = t
                imp = {}
                for n in ast.walk(t):
                    if isinstance(n, ast.ImportFrom) and n.level > 0:
                        pkg = m.split(".") if f == "__init__.py" else m.split(".")[:-1]
                        base = ".".join(pkg[:len(pkg) - (n.level - 1)] + ([n.module] if n.module else []))
                        for a in n.names:
                            full = base + "." + a.name
                            imp[a.asname or a.name] = full if full in MODS or os.path.exists(full.replace(".", "/") + ".py") else (base, a.name)
                IMPORTS[m] = imp
                for n in ast.walk(t):
                    if isinstance(n, (ast.FunctionDef,)):
                        FUNCS.setdefault((m, n.name), n)
                    if isinstance(n, ast.ClassDef):
                        for b in n.body:
                            if isinstance(b, ast.FunctionDef):
                                FUNCS[(m, n.name + "." + b.name)] = b
def resolve(m, call):
    f = call.func; imp = IMPORTS[m]
    if isinstance(f, ast.Name):
        if (m, f.id) in FUNCS: return (m, f.id)
        t = imp.get(f.id)
        if isinstance(t, tuple): return (t[0], t[1]) if (t[0], t[1]) in FUNCS else ((t[0], t[1] + ".__init__") if (t[0], t[1] + ".__init__") in FUNCS else None)
    if isinstance(f, ast.Attribute):
        v = f.value
        if isinstance(v, ast.Name):
            t = imp.get(v.id)
            if isinstance(t, str) and (t, f.attr) in FUNCS: return (t, f.attr)
            if isinstance(t, str):
                for k in FUNCS:  # a class's constructor or classmethod: mod.Class.of
                    pass
            if isinstance(t, tuple) and (t[0], t[1] + "." + f.attr) in FUNCS: return (t[0], t[1] + "." + f.attr)
        if isinstance(v, ast.Attribute) and isinstance(v.value, ast.Name):
            t = imp.get(v.value.id)
            if isinstance(t, str) and (t, v.attr + "." + f.attr) in FUNCS: return (t, v.attr + "." + f.attr)
    return None
CARRIERS = set(sys.argv[1].split(",")) if len(sys.argv) > 1 else {"args"}
seen, files, climbs, edges = set(), set(), [], []
def visit(key, params):
    if key in seen: return
    seen.add(key); files.add(key[0])
    fn = FUNCS[key]; m = key[0]
    names = set(params)
    for n in ast.walk(fn):  # a copy of the carrier: x = copy.copy(carrier)
        if (isinstance(n, ast.Assign) and isinstance(n.value, ast.Call) and len(n.targets) == 1
                and isinstance(n.targets[0], ast.Name) and any(isinstance(a, ast.Name) and a.id in names for a in n.value.args)
                and isinstance(n.value.func, ast.Attribute) and n.value.func.attr == "copy"):
            names.add(n.targets[0].id)
        if (isinstance(n, ast.Assign) and isinstance(n.value, ast.Attribute) and isinstance(n.value.value, ast.Name)
                and n.value.value.id in names and n.value.attr == "options"):  # o = frame.options
            for tg in n.targets:
                for x in ast.walk(tg):
                    if isinstance(x, ast.Name): names.add(x.id)
        if (isinstance(n, ast.Assign) and isinstance(n.value, ast.Tuple)):  # o, vols, ... = frame.options, ...
            for tg, v in zip(getattr(n.targets[0], "elts", []), n.value.elts):
                if isinstance(v, ast.Attribute) and isinstance(v.value, ast.Name) and v.value.id in names and v.attr == "options" and isinstance(tg, ast.Name):
                    names.add(tg.id)
    for n in ast.walk(fn):
        if not isinstance(n, ast.Call): continue
        passed = [i for i, a in enumerate(n.args) if isinstance(a, ast.Name) and a.id in names]
        kw = [k.arg for k in n.keywords if isinstance(k.value, ast.Name) and k.value.id in names]
        if not passed and not kw: continue
        tgt = resolve(m, n)
        if tgt is None: continue
        cfn = FUNCS[tgt]
        ps = [a.arg for a in cfn.args.args]
        if ps and ps[0] in ("self", "cls"): ps = ps[1:]
        got = {ps[i] for i in passed if i < len(ps)} | set(kw)
        if cfn.args.vararg: got.add(cfn.args.vararg.arg)
        if not got: continue
        edges.append((key, tgt))
        if rank(tgt[0]) is not None and rank(m) is not None and rank(tgt[0]) > rank(m):
            climbs.append((key, tgt))
        visit(tgt, got)
START = sys.argv[2] if len(sys.argv) > 2 else "addon.cli.main:cmd_render:args"
for st in START.split(";"):
    mod, fn, ps = st.split(":")
    visit((mod, fn), ps.split(","))
for k in sorted(seen): print("stay", k[0], k[1])
for c in climbs: print("CLIMB", c)
print(f"{len(seen)} stays in {len(files)} files, {len(climbs)} climbs")
for f in sorted(files): print("  file", f)
