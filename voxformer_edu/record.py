"""Rerun recordings of every intermediate 3D state (rerun-sdk 0.41), for demos and teaching.

A `Recorder` writes one `.rrd` file that the Rerun viewer opens (`rerun scene.rrd`, the viewer
of the same rerun-sdk 0.41, or the one `rerun-notebook` 0.41 bundles: `show` puts it in a
notebook cell, offline); it never starts or connects to a viewer process itself. Everything lives under the entity "world",
which is the LiDAR frame with Z up (x forward, y left, z up; metres), the frame of the SSC
grid. Entity paths are the caller's choice; a typical set is::

    world/camera           camera 2: pose, pinhole, world/camera/image, world/camera/depth
    world/pseudo_points    the pseudo point cloud from depth (paper Eq. 1)
    world/m_in, world/m_out  stage-1 occupancy before and after correction (§3.3)
    world/proposals        the voxel queries kept by the proposal (Eq. 2)
    world/attention        a few queries; their image samples on world/camera/image/attention (Eq. 4)
    world/prediction       stage-2 output; world/ground_truth; world/errors

An AnnotationContext on "world" gives each class id its SemanticKITTI name and colour
(255 is "ignored", light grey), so voxel boxes and points only carry class ids, and no text:
the class of a box shows in the viewer's selection panel when the box is selected (the
annotation context is the legend), never as a label on each of thousands of boxes. That setup is static; everything
else is stamped on the "frame" sequence timeline (`Recorder.set_frame`), the only timeline
of the file (rerun's wall-clock "log_time" is switched off).

Every file carries a blueprint, the viewer's layout: `blueprint` builds one (3D views side by
side, e.g. prediction | ground truth, the camera image with whatever is logged on it below,
entities that are there but switched off by default, and where each 3D view's eye starts:
`look_at`, `CHASE_VIEW`, `TOP_VIEW`); a Recorder without one gets a single 3D view of
everything plus the camera image.

`read_entities` reads a file back with `rerun.chunk.RrdReader` to check what it holds, and
`read_blueprint` the views of its blueprint.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from voxformer_edu.geometry import split_projection
from voxformer_edu.grid import VoxelGrid
from voxformer_edu.kitti import CLASS_COLORS, CLASS_NAMES, IGNORE, N_CLASSES
from voxformer_edu.drawing import IGNORED_COLOR, OCCUPIED_COLOR, check_voxel_grid, grid_of, occupied_voxels

__all__ = ["WORLD", "NOTEBOOK_ASSET_VARIABLE", "class_annotations", "look_at", "CHASE_VIEW", "TOP_VIEW", "blueprint",
           "Recorder", "show", "read_entities", "read_blueprint"]

WORLD = "world"  # root entity: the LiDAR frame, Z up
# rerun-notebook loads its viewer from app.rerun.io unless told otherwise; "serve-local" serves the
# copy bundled in the package from the kernel's machine (offline). rerun-notebook reads the variable
# once, when first imported, so it is set (unless set already) when this module is imported.
NOTEBOOK_ASSET_VARIABLE = "RERUN_NOTEBOOK_ASSET"
os.environ.setdefault(NOTEBOOK_ASSET_VARIABLE, "serve-local")


def class_annotations() -> rr.AnnotationContext:
    """The AnnotationContext of the 20 SSC classes (ids 0..19) plus 255 "ignored" (grey)."""
    infos = [rr.AnnotationInfo(id=c, label=CLASS_NAMES[c], color=tuple(int(v) for v in CLASS_COLORS[c]))
             for c in range(N_CLASSES)]
    infos.append(rr.AnnotationInfo(id=IGNORE, label="ignored", color=IGNORED_COLOR))
    return rr.AnnotationContext(infos)


def look_at(target, position, up=(0.0, 0.0, 1.0)) -> rrb.EyeControls3D:
    """Where a 3D view's eye starts: at `position`, looking at `target` (an orbit around it).

    Args:
        target: (3,) point in the "world" (LiDAR) frame, metres, that the eye looks at and
            orbits around.
        position: (3,) position of the eye in the same frame, metres.
        up: (3,) direction that is up on the screen (z, the LiDAR frame's up, by default).

    Returns:
        a `rerun.blueprint.EyeControls3D` for `blueprint(..., eyes=...)`.
    """
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[float(v) for v in position],
                             look_target=[float(v) for v in target], eye_up=[float(v) for v in up])


# The grid from behind and above the ego car (at the origin), looking down the road: the near half of the volume.
CHASE_VIEW = look_at(target=(20.0, 0.0, -1.0), position=(-14.0, 0.0, 17.0))
# The whole grid from above, forward (x) up the screen, left (y) to the left, as the bird's-eye figures.
TOP_VIEW = look_at(target=(25.6, 0.0, -2.0), position=(25.6, 0.0, 62.0), up=(1.0, 0.0, 0.0))


def blueprint(views: dict[str, list[str]], camera: str | None = None, hidden=(),
              image_entities=("image",), eyes=None) -> rrb.Blueprint:
    """The viewer layout of a recording: 3D views side by side, the camera image below.

    Args:
        views: mapping from a view's title to the entity paths it shows (each with
            everything below it), e.g. {"prediction": ["world/prediction"], "ground truth":
            ["world/ground_truth"]}; one 3D view per entry, left to right, all in the
            "world" frame (Z up).
        camera: entity path of a camera logged with `Recorder.log_camera` (e.g.
            "world/camera"), or None. Its frustum and image are drawn in every 3D view, and a
            2D view below them shows the image with what is logged on it (e.g. attention
            samples at "world/camera/image/attention"); the depth image is left out.
        hidden: entity paths that stay in the views but start switched off (tick them on in
            the viewer's blueprint panel), e.g. the unscored part of a prediction.
        image_entities: the camera's children shown in its 2D view and 3D frustum.
        eyes: optional mapping from a view's title to where its eye starts (`look_at`,
            `CHASE_VIEW`, `TOP_VIEW`), so that the view opens on what it is about; a view
            without one frames everything in it.

    Returns:
        a `rerun.blueprint.Blueprint` (pass it to `Recorder(..., blueprint=...)`).
    """
    if not views:
        raise ValueError("blueprint needs at least one 3D view: views maps a title to entity paths")
    eyes = {} if eyes is None else dict(eyes)
    unknown = sorted(set(eyes) - set(views))
    if unknown:
        raise ValueError(f"eyes names views that are not in views: {unknown}; the views are {list(views)}")
    camera_parts = [] if camera is None else [f"+ {camera}"] + [f"+ {camera}/{c}/**" for c in image_entities]
    overrides = {path: rrb.EntityBehavior(visible=False) for path in hidden}
    spatial = []
    for name, entities in views.items():
        if isinstance(entities, str):
            raise ValueError(f"views[{name!r}] must be a list of entity paths, got the string {entities!r}")
        contents = [f"+ {WORLD}"] + [f"+ {e}/**" for e in entities] + camera_parts
        spatial.append(rrb.Spatial3DView(origin=WORLD, contents=contents, name=name, eye_controls=eyes.get(name),
                                         overrides={p: o for p, o in overrides.items()
                                                    if any(p == e or p.startswith(e + "/") for e in entities)}))
    top = rrb.Horizontal(*spatial) if len(spatial) > 1 else spatial[0]
    if camera is None:
        return rrb.Blueprint(top, collapse_panels=True)
    image = rrb.Spatial2DView(origin=camera, contents=[f"+ $origin/{c}/**" for c in image_entities],
                              name="camera image",
                              overrides={p: o for p, o in overrides.items() if p.startswith(camera + "/")})
    return rrb.Blueprint(rrb.Vertical(top, image, row_shares=[3, 2]), collapse_panels=True)


class Recorder:
    """Write intermediate 3D states of the pipeline to a `.rrd` file.

    Use it as a context manager (the file is complete when the block exits) or call
    `close()`. What is logged before the first `set_frame` goes to frame 0::

        with Recorder("scene.rrd") as rec:
            rec.set_frame(0)
            rec.log_camera("world/camera", image, calib["P2"], calib["Tr"], depth=depth)
            rec.log_voxels("world/prediction", prediction)

    Args:
        path: the `.rrd` file to write (its folder is created; an existing file is replaced).
        application_id: the application id the viewer groups recordings by.
        blueprint: the viewer layout stored in the file (`blueprint(...)`); None: one 3D view
            of "world" and, when a camera was logged, its image below (sent on `close`).
    """

    def __init__(self, path: str | os.PathLike, application_id: str = "voxformer_edu",
                 blueprint: rrb.Blueprint | None = None):
        self.path = Path(path)
        self._blueprint = blueprint
        self._cameras: list[str] = []
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = rr.RecordingStream(application_id)
        self._stream.set_log_time_enabled(False)  # the "frame" timeline is the only clock
        self._stream.save(self.path)
        self._closed = False
        self._log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log(WORLD, class_annotations(), static=True)
        self.set_frame(0)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def _log(self, entity: str, *archetypes, static: bool = False) -> None:
        if self._closed:
            raise RuntimeError(f"Recorder({self.path}) is closed; nothing more can be logged to it")
        self._stream.log(entity, *archetypes, static=static, strict=True)

    def set_frame(self, frame: int) -> None:
        """Stamp what is logged next with `frame` on the "frame" sequence timeline."""
        self._stream.set_time("frame", sequence=int(frame))

    def log_camera(self, entity: str, image, P2, Tr, depth=None) -> None:
        """Log camera 2: its pose in the LiDAR frame, its pinhole model, image and depth.

        The pose is that of camera 2, not camera 0: `Tr` maps LiDAR points to camera 0 and
        camera 2 is camera 0 shifted by t (`geometry.split_projection`), so a LiDAR point X
        sits at R X + T + t in camera 2 (R, T from `Tr`); the Transform3D logged at
        `entity` is the inverse of that map. Camera axes are RDF (x right, y down, z forward).
        The image goes to `entity/image`, the depth to `entity/depth`.

        Args:
            entity: entity path of the camera, e.g. "world/camera".
            image: uint8 array of shape (H, W, 3) giving the RGB image.
            P2: array of shape (3, 4) giving camera 2's projection matrix (pixels).
            Tr: array of shape (4, 4) giving the LiDAR -> camera-0 transform (metres).
            depth: optional float array of shape (H, W) giving camera-2 depth in metres
                (0 = none), logged as a DepthImage with 1 unit = 1 m.
        """
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be a uint8 RGB array of shape (H, W, 3), got {image.dtype} {image.shape}")
        P2 = np.asarray(P2, dtype=np.float64)
        Tr = np.asarray(Tr, dtype=np.float64)
        if P2.shape != (3, 4):
            raise ValueError(f"P2 must be a (3, 4) projection matrix, got shape {P2.shape}")
        if Tr.shape != (4, 4):
            raise ValueError(f"Tr must be a (4, 4) LiDAR -> camera-0 transform, got shape {Tr.shape}")
        H, W = image.shape[:2]
        if entity not in self._cameras:
            self._cameras.append(entity)
        K, t = split_projection(P2)
        cam2_from_lidar = Tr.copy()
        cam2_from_lidar[:3, 3] += t
        lidar_from_cam2 = np.linalg.inv(cam2_from_lidar)
        self._log(entity, rr.Transform3D(translation=lidar_from_cam2[:3, 3], mat3x3=lidar_from_cam2[:3, :3]))
        self._log(entity, rr.Pinhole(image_from_camera=K, resolution=[W, H], camera_xyz=rr.ViewCoordinates.RDF))
        self._log(f"{entity}/image", rr.Image(image))
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != (H, W):
                raise ValueError(f"depth must have the image's shape {(H, W)} (H, W), got {depth.shape}")
            depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
            self._log(f"{entity}/depth", rr.DepthImage(depth, meter=1.0))

    def log_points(self, entity: str, points, colors=None, class_ids=None, radii: float = 0.05) -> None:
        """Log a point cloud in the LiDAR frame.

        Args:
            entity: entity path, e.g. "world/pseudo_points".
            points: float array of shape (N, 3) giving LiDAR-frame points in metres.
            colors: optional uint8 array of shape (N, 3) or (3,) giving RGB per point (or
                one for all).
            class_ids: optional integer array of shape (N,) giving train ids (0..19, 255),
                coloured by the annotation context when `colors` is None.
            radii: point radius in metres.
        """
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        N = len(points)
        if colors is not None:
            colors = np.asarray(colors)
            if colors.shape not in ((N, 3), (3,)) or colors.dtype != np.uint8:
                raise ValueError(f"colors must be uint8 of shape ({N}, 3) or (3,), got {colors.dtype} {colors.shape}")
        if class_ids is not None:
            class_ids = np.asarray(class_ids)
            if class_ids.shape != (N,):
                raise ValueError(f"class_ids must have shape ({N},), one per point, got {class_ids.shape}")
            class_ids = class_ids.astype(np.uint16)
        self._log(entity, rr.Points3D(points, colors=colors, class_ids=class_ids, radii=radii,
                                      show_labels=False))  # the class shows when selected, not as text on every point

    def log_image_points(self, entity: str, uv, colors=None, radii=1.0) -> None:
        """Log 2D points on a camera's image, e.g. "world/camera/image/attention".

        Args:
            entity: entity path under a camera's image (`log_camera`'s `entity/image`).
            uv: float array of shape (N, 2) giving pixel coordinates (u, v) in P2's
                convention (pixel i's centre at i); rerun's pixel centres sit at i + 0.5.
            colors: optional uint8 array of shape (N, 3) or (3,) giving RGB.
            radii: radius in pixels, one for all or an array of shape (N,).
        """
        uv = np.asarray(uv, dtype=np.float32)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must have shape (N, 2), got {uv.shape}")
        if colors is not None and (np.asarray(colors).dtype != np.uint8 or np.shape(colors) not in ((len(uv), 3), (3,))):
            raise ValueError(f"colors must be uint8 of shape ({len(uv)}, 3) or (3,), got {np.shape(colors)}")
        self._log(entity, rr.Points2D(uv + 0.5, colors=colors, radii=radii))

    def log_voxels(self, entity: str, grid, voxels: VoxelGrid | None = None, show_ignored: bool = False,
                   color=None) -> None:
        """Log the occupied voxels of a grid as solid boxes at the voxel centres.

        A train-id grid draws every voxel that is not 0 (empty) with its class id, so the
        annotation context colours and names it; 255 is drawn (as "ignored") only when
        `show_ignored`. A bool grid draws its True voxels in `OCCUPIED_COLOR`. The boxes
        are built in one vectorised step; about 100k of them log in well under a second.

        Args:
            entity: entity path, e.g. "world/prediction".
            grid: array of shape (X, Y, Z) giving train ids (0..19, 255) or booleans,
                indexed [x, y, z] in the LiDAR frame.
            voxels: the `grid.VoxelGrid` of `grid`; None: the SSC volume at its shape
                (0.2 m voxels for 256 x 256 x 32, 0.4 m for 128 x 128 x 16).
            show_ignored: also draw voxels labelled 255.
            color: optional (3,) uint8 RGB for every box, overriding the class colours
                (the class ids are still logged, e.g. for an "errors" layer in red).
        """
        grid = check_voxel_grid(grid, "grid")
        voxels = grid_of(grid.shape) if voxels is None else voxels
        centres, labels = occupied_voxels(grid, voxels, hide_ignored=not show_ignored)
        if color is None and labels is None:
            color = OCCUPIED_COLOR
        colors = None
        if color is not None:
            colors = np.asarray(color)
            if colors.shape != (3,):
                raise ValueError(f"color must be one RGB triple of shape (3,), got shape {colors.shape}")
            colors = colors.astype(np.uint8).reshape(1, 3)  # (1, 3)
        class_ids = None if labels is None else labels.astype(np.uint16)
        # One half-size and one colour are shared by all boxes (rerun repeats a single value). No text per box:
        # the annotation context names the class of a selected box, and thousands of labels would hide the voxels.
        self._log(entity, rr.Boxes3D(centers=centres, half_sizes=[[voxels.voxel_size / 2] * 3], class_ids=class_ids,
                                     colors=colors, fill_mode="solid", show_labels=False))

    def close(self) -> None:
        """Write the blueprint, flush everything and close the file (also done on leaving a `with` block)."""
        if self._closed:
            return
        layout = self._blueprint
        if layout is None:
            layout = blueprint({"scene": [WORLD]}, camera=self._cameras[0] if self._cameras else None)
        self._stream.send_blueprint(layout)
        self._stream.flush()
        self._stream.disconnect()
        self._closed = True


    def show(self, width: int | str = "auto", height: int = 560):
        """`show(self.path, ...)`: the closed recording in a viewer inside the notebook cell."""
        if not self._closed:
            raise RuntimeError(f"Recorder({self.path}) is still open: show it after the `with` block (or close())")
        return show(self.path, width=width, height=height)


def show(path: str | os.PathLike, width: int | str = "auto", height: int = 560):
    """A Rerun viewer inside a notebook cell, showing a saved recording with its blueprint.

    Uses the viewer that `rerun-notebook` bundles (same version as rerun-sdk, 0.41), served
    from the kernel's own machine, so it works offline: unless RERUN_NOTEBOOK_ASSET is set
    already, importing this module sets it to "serve-local" (rerun-notebook reads it once, on
    its first import, so import `record` first). The
    recording's bytes are sent to the widget when the notebook's front end opens it; make it
    the last expression of a cell (or `display` it). Outside a notebook front end (nbconvert,
    nbval) the widget is built and nothing is drawn.

    Args:
        path: a `.rrd` file written by `Recorder` (closed).
        width: widget width in pixels, or "auto" (the cell's width).
        height: widget height in pixels.

    Returns:
        the `rerun_notebook.Viewer` widget.

    Raises:
        FileNotFoundError: there is no such recording.
        ImportError: rerun-notebook is not installed (`pip install -e ".[notebooks]"`).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    try:
        from rerun_notebook import Viewer
    except ImportError as e:
        raise ImportError("record.show needs rerun-notebook (the notebooks extra: pip install -e \".[notebooks]\"); "
                          f"without it, open the file with `rerun {path}`") from e
    viewer = Viewer(width=width, height=height)
    viewer.send_rrd(path.read_bytes())
    return viewer


def read_blueprint(path: str | os.PathLike) -> list[dict]:
    """The views of a saved recording's blueprint, to check a layout.

    Args:
        path: a `.rrd` file written by `Recorder` (closed).

    Returns:
        one dict per view, in no particular order: "name" (its title), "kind" ("3D", "2D"),
        "origin" (entity path), "contents" (the entity queries, e.g. "+ world/prediction/**"),
        "hidden" (entity paths switched off by default in it) and "eye" (None, or the
        starting eye's "position" and "look_target", each [x, y, z] in metres).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    reader = RrdReader(path)
    values: dict[str, dict[str, list]] = {}
    for store in reader.blueprints():
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            for i, field in enumerate(batch.schema):
                meta = field.metadata or {}
                if meta.get(b"rerun:kind") == b"data":
                    rows = batch.column(i).to_pylist()
                    values.setdefault(chunk.entity_path.lstrip("/"), {})[meta[b"rerun:component"].decode()] = rows[-1]
    views = []
    for entity, comps in values.items():
        if "ViewBlueprint:class_identifier" not in comps:
            continue
        hidden = [e[len(entity) + len("/ViewContents/overrides/"):-len("/visualizers")]
                  for e, c in values.items()
                  if e.startswith(entity + "/ViewContents/overrides/") and c.get("EntityBehavior:visible") == [False]]
        eye = values.get(entity + "/EyeControls3D", {})
        views.append({"name": (comps.get("ViewBlueprint:display_name") or [None])[0],
                      "kind": comps["ViewBlueprint:class_identifier"][0],
                      "origin": (comps.get("ViewBlueprint:space_origin") or [None])[0],
                      "contents": values.get(entity + "/ViewContents", {}).get("ViewContents:query", []),
                      "hidden": sorted(hidden),
                      "eye": {"position": eye["EyeControls3D:position"][0],
                              "look_target": eye["EyeControls3D:look_target"][0]} if eye else None})
    return views


def read_entities(path: str | os.PathLike) -> dict[str, set[str]]:
    """Entity paths of a saved recording and the components logged to each.

    Args:
        path: a `.rrd` file written by `Recorder` (closed).

    Returns:
        dict from entity path, written as it was logged ("world/camera", no leading
        slash), to the set of its component names ("Pinhole:image_from_camera",
        "Boxes3D:centers", ...); rerun's own entities (such as "__properties") are left out.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such recording")
    entities: dict[str, set[str]] = {}
    for chunk in RrdReader(path).stream():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        components = entities.setdefault(entity, set())
        for field in chunk.to_record_batch().schema:
            meta = field.metadata or {}
            if meta.get(b"rerun:kind") == b"data":
                components.add(meta[b"rerun:component"].decode())
    return entities
