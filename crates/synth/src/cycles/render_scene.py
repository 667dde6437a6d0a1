# Renders one detr-pose scene description with Blender Cycles (crates/synth/src/cycles.rs writes the
# description and runs this script; the binary embeds it):
#
#   blender -b --factory-startup -noaudio -P render_scene.py -- SCENE.json OUT_DIR
#
# Writes OUT_DIR/rgb.png (8-bit sRGB) and OUT_DIR/index.u16 (the object index pass, object index + 1,
# 0 elsewhere; little-endian uint16, rows top to bottom). Failures print one `DETR_POSE_ERROR:` line and
# exit with status 2.
import json
import math
import struct
import sys

import bpy
from mathutils import Matrix


def fail(message):
    print("DETR_POSE_ERROR: " + message, flush=True)
    sys.exit(2)


args = sys.argv[sys.argv.index("--") + 1:]
if len(args) != 2:
    fail("usage: blender -b -P render_scene.py -- SCENE.json OUT_DIR")
S = json.load(open(args[0]))
OUT = args[1]

bpy.ops.wm.read_factory_settings(use_empty=True)
scene = bpy.context.scene
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = int(S["samples"])
scene.cycles.use_adaptive_sampling = False
scene.cycles.seed = int(S["seed"])
if S["denoise"]:
    if "openimagedenoise" not in dir(bpy.app.build_options):
        fail("this Blender is built without OpenImageDenoise (Debian's is): render without --cycles-denoise, or with a Blender from blender.org")
    scene.cycles.use_denoising = True
    scene.cycles.denoiser = "OPENIMAGEDENOISE"
else:
    scene.cycles.use_denoising = False
if S["threads"]:
    scene.render.threads_mode = "FIXED"
    scene.render.threads = int(S["threads"])
scene.render.resolution_x = int(S["width"])
scene.render.resolution_y = int(S["height"])
scene.render.resolution_percentage = 100
scene.render.film_transparent = False
scene.view_settings.view_transform = "Standard"
scene.view_settings.look = "None"
scene.view_settings.exposure = float(S["exposure_stops"])
scene.view_settings.gamma = 1.0
scene.render.image_settings.file_format = "PNG"
scene.render.image_settings.color_mode = "RGB"
scene.render.image_settings.color_depth = "8"

# The world: the ambient term as a uniform background.
world = bpy.data.worlds.new("ambient")
world.use_nodes = True
background = world.node_tree.nodes["Background"]
background.inputs["Color"].default_value = (*S["ambient"], 1.0)
background.inputs["Strength"].default_value = 1.0
scene.world = world

# The camera: OpenCV pinhole -> Blender (looks down its -z, y up), pixel centres at i + 0.5.
cam = S["camera"]
width, height = int(S["width"]), int(S["height"])
camera_data = bpy.data.cameras.new("camera")
camera_data.sensor_fit = "HORIZONTAL"
camera_data.sensor_width = 36.0
camera_data.lens = cam["fx"] * 36.0 / width
camera_data.shift_x = (0.5 * width - (cam["cx"] + 0.5)) / width
camera_data.shift_y = ((cam["cy"] + 0.5) - 0.5 * height) / width
camera_data.clip_start = 0.01
camera_data.clip_end = 100.0
scene.render.pixel_aspect_x = 1.0
scene.render.pixel_aspect_y = cam["fx"] / cam["fy"]
camera = bpy.data.objects.new("camera", camera_data)
scene.collection.objects.link(camera)
cv_to_blender = Matrix(((1, 0, 0, 0), (0, -1, 0, 0), (0, 0, -1, 0), (0, 0, 0, 1)))
camera.matrix_world = Matrix([S["camera"]["world_from_camera"][4 * r:4 * r + 4] for r in range(4)]) @ cv_to_blender
scene.camera = camera

# Lights: spherical area lights.
for i, light in enumerate(S["lights"]):
    data = bpy.data.lights.new("light%d" % i, type="POINT")
    data.energy = float(light["power_w"])
    data.color = light["color"]
    data.shadow_soft_size = float(light["radius_m"])
    obj = bpy.data.objects.new("light%d" % i, data)
    obj.location = light["position"]
    scene.collection.objects.link(obj)


def principled(name, m):
    """A Principled BSDF material of `m` (albedo, specular, roughness, metallic), its nodes and the
    BSDF node, so that textures can drive the base colour."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*m["albedo"], 1.0)
    bsdf.inputs["Specular"].default_value = min(1.0, float(m["specular"]))
    bsdf.inputs["Roughness"].default_value = float(m["roughness"])
    bsdf.inputs["Metallic"].default_value = float(m["metallic"])
    return mat, bsdf


def math_node(tree, op, a, b=None):
    node = tree.nodes.new("ShaderNodeMath")
    node.operation = op
    for k, value in enumerate((a, b)):
        if value is None:
            continue
        if isinstance(value, (int, float)):
            node.inputs[k].default_value = float(value)
        else:
            tree.links.new(value, node.inputs[k])
    return node.outputs[0]


def parity(tree, value):
    """value - 2 floor(value / 2): 0 or 1 for a whole number (negative ones included)."""
    half = math_node(tree, "FLOOR", math_node(tree, "DIVIDE", value, 2.0))
    return math_node(tree, "SUBTRACT", value, math_node(tree, "MULTIPLY", half, 2.0))


def mix_colour(tree, factor, a, b, bsdf_input):
    """Base colour = a where factor is 0, b where it is 1."""
    mix = tree.nodes.new("ShaderNodeMixRGB")
    mix.blend_type = "MIX"
    tree.links.new(factor, mix.inputs["Fac"])
    for slot, colour in ((1, a), (2, b)):
        if isinstance(colour, (list, tuple)):
            mix.inputs[slot].default_value = (*colour, 1.0)
        else:
            tree.links.new(colour, mix.inputs[slot])
    tree.links.new(mix.outputs[0], bsdf_input)
    return mix.outputs[0]


def object_coordinates(tree):
    coords = tree.nodes.new("ShaderNodeTexCoord")
    separate = tree.nodes.new("ShaderNodeSeparateXYZ")
    tree.links.new(coords.outputs["Object"], separate.inputs[0])
    return separate.outputs


def labelled(name, m):
    """The ray caster's label: the band z_min <= z <= z_max (object frame) in the label colour, every
    other of its 2 * stripes sectors around z mixed half with the main colour."""
    mat, bsdf = principled(name, m)
    label = m["label"]
    if not label:
        return mat
    tree = mat.node_tree
    xyz = object_coordinates(tree)
    inside = math_node(
        tree,
        "MULTIPLY",
        math_node(tree, "GREATER_THAN", xyz[2], label["z_min"] - 1e-7),
        math_node(tree, "LESS_THAN", xyz[2], label["z_max"] + 1e-7),
    )
    colour = label["albedo"]
    if label["stripes"] > 0:
        turn = math_node(tree, "ADD", math_node(tree, "DIVIDE", math_node(tree, "ARCTAN2", xyz[1], xyz[0]), 2 * math.pi), 0.5)
        sector = math_node(tree, "FLOOR", math_node(tree, "MULTIPLY", turn, 2.0 * label["stripes"]))
        half = [0.5 * (a + b) for a, b in zip(label["albedo"], m["albedo"])]
        mix = tree.nodes.new("ShaderNodeMixRGB")
        tree.links.new(parity(tree, sector), mix.inputs["Fac"])
        mix.inputs[1].default_value = (*label["albedo"], 1.0)
        mix.inputs[2].default_value = (*half, 1.0)
        colour = mix.outputs[0]
    mix_colour(tree, inside, m["albedo"], colour, bsdf.inputs["Base Color"])
    return mat


def mesh_object(name, vertices, triangle_lists, materials, matrix=None, smooth=True):
    """One object of several triangle lists (one material each); vertices in the object's frame."""
    verts, faces, material_of_face = [], [], []
    for k, (flat_vertices, flat_triangles) in enumerate(zip(vertices, triangle_lists)):
        base = len(verts)
        verts += [tuple(flat_vertices[3 * i:3 * i + 3]) for i in range(len(flat_vertices) // 3)]
        faces += [tuple(base + flat_triangles[3 * i + j] for j in range(3)) for i in range(len(flat_triangles) // 3)]
        material_of_face += [k] * (len(flat_triangles) // 3)
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    for mat in materials:
        mesh.materials.append(mat)
    for polygon, k in zip(mesh.polygons, material_of_face):
        polygon.material_index = k
        polygon.use_smooth = smooth
    if smooth:
        mesh.use_auto_smooth = True
        mesh.auto_smooth_angle = math.radians(35.0)
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    if matrix is not None:
        obj.matrix_world = Matrix([matrix[4 * r:4 * r + 4] for r in range(4)])
    scene.collection.objects.link(obj)
    return obj


for o in S["objects"]:
    materials = [
        labelled("object%d_%d" % (o["index"], k), part["material"]) if part["labelled"] else principled("object%d_%d" % (o["index"], k), part["material"])[0]
        for k, part in enumerate(o["parts"])
    ]
    obj = mesh_object(
        "object%d" % o["index"],
        [p["vertices"] for p in o["parts"]],
        [p["triangles"] for p in o["parts"]],
        materials,
        o["world_from_object"],
    )
    obj.pass_index = o["index"] + 1

# The bin: its checker (cells of texture_cell in x, y and z, every other one 0.7 as bright), world
# coordinates (the object's frame is the world's).
b = S["bin"]
bin_material, bin_bsdf = principled("bin", b["material"])
if b["texture_cell"] > 0:
    tree = bin_material.node_tree
    xyz = object_coordinates(tree)
    cell = b["texture_cell"]
    total = math_node(
        tree,
        "ADD",
        math_node(tree, "ADD", math_node(tree, "FLOOR", math_node(tree, "DIVIDE", xyz[0], cell)), math_node(tree, "FLOOR", math_node(tree, "DIVIDE", xyz[1], cell))),
        math_node(tree, "FLOOR", math_node(tree, "DIVIDE", math_node(tree, "SUBTRACT", xyz[2], 1e-4), cell)),
    )
    dark = [0.7 * a for a in b["material"]["albedo"]]
    mix_colour(tree, parity(tree, total), b["material"]["albedo"], dark, bin_bsdf.inputs["Base Color"])
mesh_object(
    "bin",
    [p["vertices"] for p in b["parts"]],
    [p["triangles"] for p in b["parts"]],
    [bin_material] * len(b["parts"]),
    smooth=False,
)

# The table under the bin: grey, a 0.25 m checker in x and y at 0.85.
table_material, table_bsdf = principled("table", {"albedo": [0.32, 0.30, 0.28], "specular": 0.05, "roughness": (2.0 / 10.0) ** 0.25, "metallic": 0.0})
tree = table_material.node_tree
xyz = object_coordinates(tree)
total = math_node(tree, "ADD", math_node(tree, "FLOOR", math_node(tree, "DIVIDE", xyz[0], 0.25)), math_node(tree, "FLOOR", math_node(tree, "DIVIDE", xyz[1], 0.25)))
checker = mix_colour(tree, parity(tree, total), [0.32, 0.30, 0.28], [0.85 * 0.32, 0.85 * 0.30, 0.85 * 0.28], table_bsdf.inputs["Base Color"])
picture = b.get("table_image")
if picture:
    # The background image over the checker: texture coordinates u, v = R(-angle) (p - centre) / size
    # + 1/2, nearest texel, nothing outside the square (as the ray caster's TableImage::colour_at).
    coords = tree.nodes.new("ShaderNodeTexCoord")
    shift = tree.nodes.new("ShaderNodeVectorMath")
    shift.operation = "SUBTRACT"
    tree.links.new(coords.outputs["Object"], shift.inputs[0])
    shift.inputs[1].default_value = (picture["centre_m"][0], picture["centre_m"][1], 0.0)
    turn = tree.nodes.new("ShaderNodeVectorRotate")
    turn.rotation_type = "Z_AXIS"
    turn.inputs["Angle"].default_value = -picture["angle"]
    tree.links.new(shift.outputs[0], turn.inputs["Vector"])
    scale = tree.nodes.new("ShaderNodeVectorMath")
    scale.operation = "MULTIPLY_ADD"
    tree.links.new(turn.outputs[0], scale.inputs[0])
    scale.inputs[1].default_value = (1.0 / picture["size_m"], 1.0 / picture["size_m"], 0.0)
    scale.inputs[2].default_value = (0.5, 0.5, 0.0)
    texture = tree.nodes.new("ShaderNodeTexImage")
    texture.image = bpy.data.images.load(picture["path"])
    texture.interpolation = "Closest"
    texture.extension = "CLIP"
    tree.links.new(scale.outputs[0], texture.inputs["Vector"])
    over = tree.nodes.new("ShaderNodeMixRGB")
    tree.links.new(texture.outputs["Alpha"], over.inputs["Fac"])
    tree.links.new(checker, over.inputs[1])
    tree.links.new(texture.outputs["Color"], over.inputs[2])
    tree.links.new(over.outputs[0], table_bsdf.inputs["Base Color"])
top, half = b["table_top"], 20.0
mesh_object(
    "table",
    [[-half, -half, top, half, -half, top, half, half, top, -half, half, top]],
    [[0, 1, 2, 0, 2, 3]],
    [table_material],
    smooth=False,
)

# The object index pass, written by the compositor as a float OpenEXR file and read back here
# (Blender loads EXR data as it is stored: no colour transform for a Non-Color image).
scene.view_layers[0].use_pass_object_index = True
scene.use_nodes = True
tree = scene.node_tree
for node in list(tree.nodes):
    tree.nodes.remove(node)
layers = tree.nodes.new("CompositorNodeRLayers")
composite = tree.nodes.new("CompositorNodeComposite")
tree.links.new(layers.outputs["Image"], composite.inputs["Image"])
index_output = tree.nodes.new("CompositorNodeOutputFile")
index_output.base_path = OUT
index_output.format.file_format = "OPEN_EXR"
index_output.format.color_depth = "32"
index_output.format.color_mode = "RGB"
index_output.file_slots[0].path = "index"
tree.links.new(layers.outputs["IndexOB"], index_output.inputs[0])
scene.frame_current = 1

scene.render.filepath = OUT + "/rgb.png"
bpy.ops.render.render(write_still=True)

index_image = bpy.data.images.load(OUT + "/index0001.exr")
index_image.colorspace_settings.name = "Non-Color"
pixels = index_image.pixels[:]
channels = index_image.channels
if len(pixels) != channels * width * height:
    fail("the object index pass has %d values, not %d" % (len(pixels), channels * width * height))
rows = []
for y in range(height - 1, -1, -1):  # Blender's rows run bottom to top
    start = channels * y * width
    rows.append(struct.pack("<%dH" % width, *(int(round(pixels[start + channels * x])) for x in range(width))))
with open(OUT + "/index.u16", "wb") as f:
    f.write(b"".join(rows))
print("DETR_POSE_DONE", flush=True)
