"""Render a `warpfiber export` off-screen with VTK (docs/export.png): the grains as spheres scaled
by their radius and coloured by their contact force at the run's latest checkpoint, the fiber as a
tube, the floor as a line.

    python docs/render_export.py RUN.h5 docs/export.png [--width 50]

Needs the `export` extra (the vtk wheel, which renders without a display through EGL or OSMesa:
on Debian, `apt-get install libegl1 libegl-mesa0` or `libosmesa6`).
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np
import vtk
from vtk.util.numpy_support import vtk_to_numpy

from warpfiber.export import export_run


def read_at(path: Path, time: float | None):
    """The step of a VTKHDF time series at `time` (None: the last step) and its time."""
    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    times = list(reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS()))
    step = len(times) - 1 if time is None else max(i for i, t in enumerate(times) if t <= time)
    reader.SetStep(step)
    reader.Update()
    out = vtk.vtkPolyData()
    out.DeepCopy(reader.GetOutput())
    return out, times[step]


def checkpoint_time(grains: Path) -> float:
    """Displacement of the step that has contact forces (the checkpoint's)."""
    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(grains))
    reader.UpdateInformation()
    for i in range(reader.GetNumberOfSteps()):
        reader.SetStep(i)
        reader.Update()
        force = vtk_to_numpy(reader.GetOutput().GetPointData().GetArray("contact_force"))
        if not np.isnan(force).all():
            return reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())[i]
    raise SystemExit(f"{grains}: no step with contact forces (the run has no checkpoint)")


def render(export_dir: Path, png: Path, width: float, pixels: tuple[int, int]) -> None:
    t = checkpoint_time(export_dir / "grains.vtkhdf")
    grains, _ = read_at(export_dir / "grains.vtkhdf", t)
    fiber, t_fiber = read_at(export_dir / "fiber.vtkhdf", t)
    walls, _ = read_at(export_dir / "walls.vtkhdf", t)

    sphere = vtk.vtkSphereSource()
    sphere.SetRadius(1.0)  # scaled by each grain's radius
    sphere.SetThetaResolution(16)
    sphere.SetPhiResolution(12)
    glyphs = vtk.vtkGlyph3DMapper()
    glyphs.SetInputData(grains)
    glyphs.SetSourceConnection(sphere.GetOutputPort())
    glyphs.SetScaleArray("radius")
    glyphs.SetScaleModeToScaleByMagnitude()
    glyphs.SetScalarModeToUsePointFieldData()
    glyphs.SelectColorArray("contact_force")
    lut = vtk.vtkLookupTable()
    lut.SetScaleToLog10()
    lut.SetTableRange(0.3, 30.0)  # m g: a grain's weight is ~1
    lut.SetHueRange(0.66, 0.0)
    lut.SetBelowRangeColor(0.2, 0.2, 0.5, 1.0)
    lut.UseBelowRangeColorOn()
    lut.Build()
    glyphs.SetLookupTable(lut)
    glyphs.UseLookupTableScalarRangeOn()
    grain_actor = vtk.vtkActor()
    grain_actor.SetMapper(glyphs)

    radius = float(vtk_to_numpy(fiber.GetPointData().GetArray("radius"))[0])
    tube = vtk.vtkTubeFilter()
    tube.SetInputData(fiber)
    tube.SetRadius(radius)
    tube.SetNumberOfSides(24)
    tube.CappingOn()
    tube_mapper = vtk.vtkPolyDataMapper()
    tube_mapper.SetInputConnection(tube.GetOutputPort())
    tube_mapper.ScalarVisibilityOff()
    fiber_actor = vtk.vtkActor()
    fiber_actor.SetMapper(tube_mapper)
    fiber_actor.GetProperty().SetColor(0.85, 0.25, 0.85)
    fiber_actor.SetPosition(0.0, 0.0, 1.0)  # in front of the grains' spheres

    wall_mapper = vtk.vtkPolyDataMapper()
    wall_mapper.SetInputData(walls)
    wall_actor = vtk.vtkActor()
    wall_actor.SetMapper(wall_mapper)
    wall_actor.GetProperty().SetColor(0.1, 0.1, 0.1)
    wall_actor.GetProperty().SetLineWidth(3.0)

    bar = vtk.vtkScalarBarActor()
    bar.SetLookupTable(lut)
    bar.SetTitle("contact force (m g)")
    bar.SetNumberOfLabels(3)
    bar.SetOrientationToHorizontal()
    bar.SetPosition(0.62, 0.0)
    bar.SetWidth(0.35)
    bar.SetHeight(0.13)
    for prop in (bar.GetTitleTextProperty(), bar.GetLabelTextProperty()):
        prop.SetColor(0.1, 0.1, 0.1)
        prop.ShadowOff()
        prop.ItalicOff()
    label = vtk.vtkTextActor()
    label.SetInput(f"displacement {t:.1f} d (fiber at {t_fiber:.2f} d)")
    label.GetTextProperty().SetColor(0.1, 0.1, 0.1)
    label.GetTextProperty().SetFontSize(16)
    label.SetPosition(10, 10)

    ren = vtk.vtkRenderer()
    ren.SetBackground(1.0, 1.0, 1.0)
    for actor in (grain_actor, fiber_actor, wall_actor, bar, label):
        ren.AddActor(actor)
    nodes = vtk_to_numpy(fiber.GetPoints().GetData())
    top = float(vtk_to_numpy(grains.GetPoints().GetData())[:, 1].max()) + 1.0
    bottom = -0.18 * top  # a margin below the floor for the labels
    cx, cy = float(nodes[:, 0].mean()), 0.5 * (top + bottom)
    cam = ren.GetActiveCamera()
    cam.ParallelProjectionOn()
    cam.SetFocalPoint(cx, cy, 0.0)
    cam.SetPosition(cx, cy, 100.0)
    cam.SetViewUp(0.0, 1.0, 0.0)
    cam.SetParallelScale(max(0.5 * width * pixels[1] / pixels[0], 0.5 * (top - bottom)))
    ren.ResetCameraClippingRange()

    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(*pixels)
    window.AddRenderer(ren)
    window.Render()
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.Update()
    writer = vtk.vtkPNGWriter()
    writer.SetCompressionLevel(9)
    writer.SetFileName(str(png))
    writer.SetInputConnection(grab.GetOutputPort())
    writer.Write()
    from PIL import Image  # Pillow comes with matplotlib

    # a palette of 256 colours: a small file for the docs
    Image.open(png).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(png, optimize=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="run file (HDF5) with a checkpoint")
    p.add_argument("png", help="image to write")
    p.add_argument("--width", type=float, default=50.0, help="width of the view about the fiber, d (default 50)")
    p.add_argument("--pixels", type=int, nargs=2, default=(1200, 380), help="image size (default 1200 380)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        export_run(args.run, tmp)
        render(Path(tmp), Path(args.png), args.width, tuple(args.pixels))
    print(args.png)


if __name__ == "__main__":
    main()
