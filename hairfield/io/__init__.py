"""Files in and out: groom files, VTK files, the output folder, and pictures.

`groom` reads and writes hair files (.hair, .data, .ply, .usd); `vtk` the VTK XML files
ParaView and pyvista open; `output` the staged output folder and `summary.json`;
`render` the PNG pictures (matplotlib, imported only when drawing).
"""
