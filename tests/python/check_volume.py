"""Checks a NIfTI written by `arthrocut volume` against independent readers.

usage: check_volume.py OURS.nii.gz --dicom DIR      (pydicom reads the series itself)
       check_volume.py OURS.nii.gz --nifti SRC.nii  (nibabel reads the source itself)

pydicom path: slices sorted by ImagePositionPatient projected on the slice normal, modality
LUT applied (RescaleSlope/Intercept), the LPS affine built from IOP, PixelSpacing and IPP as
PS3.3 C.7.6.2.1.1 defines, then converted to RAS. The NIfTI written by arthrocut must hold the
same values (float32) and the same affine (sform and qform) within 1e-4 mm.
Exit status 0 when every check passes; prints one line per check.
"""

import argparse
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom

TOL_MM = 1e-4
failures = 0


def check(ok, what):
    global failures
    print(("ok   " if ok else "FAIL ") + what)
    if not ok:
        failures += 1


def dicom_volume(folder):
    slices = []
    for p in sorted(Path(folder).rglob("*")):
        if not p.is_file():
            continue
        try:
            ds = pydicom.dcmread(p)
        except pydicom.errors.InvalidDicomError:
            continue
        if "PixelData" not in ds:
            continue
        slices.append(ds)
    iop = np.array(slices[0].ImageOrientationPatient, dtype=float)
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    slices.sort(key=lambda d: float(np.dot(np.array(d.ImagePositionPatient, dtype=float), normal)))
    ps = np.array(slices[0].PixelSpacing, dtype=float)  # (row spacing, column spacing)
    first = np.array(slices[0].ImagePositionPatient, dtype=float)
    last = np.array(slices[-1].ImagePositionPatient, dtype=float)
    step = (last - first) / (len(slices) - 1)
    lps = np.eye(4)
    lps[:3, 0] = row * ps[1]
    lps[:3, 1] = col * ps[0]
    lps[:3, 2] = step
    lps[:3, 3] = first
    hu = np.stack([d.pixel_array * float(d.get("RescaleSlope", 1)) + float(d.get("RescaleIntercept", 0))
                   for d in slices])  # [k, row j, column i]
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps
    return hu.transpose(2, 1, 0), ras


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ours")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--dicom")
    g.add_argument("--nifti")
    a = ap.parse_args()
    ours = nib.load(a.ours)
    hdr = ours.header
    check(hdr["sizeof_hdr"] == 348 and hdr.get_data_dtype() == np.float32, "arthrocut wrote NIfTI-1 float32")
    check(int(hdr["sform_code"]) > 0 and int(hdr["qform_code"]) > 0, "sform and qform are both set")
    data = np.asarray(ours.dataobj, dtype=np.float64)
    if a.dicom:
        want, affine = dicom_volume(a.dicom)
        source = f"pydicom on {a.dicom}"
    else:
        src = nib.load(a.nifti)
        want, affine = np.asarray(src.get_fdata(dtype=np.float64)), src.affine
        source = f"nibabel on {a.nifti}"
    check(data.shape == want.shape, f"shape {data.shape} == {want.shape} ({source})")
    if data.shape == want.shape:
        worst = float(np.max(np.abs(data - want)))
        # float32 keeps integers up to 2^24 exactly; allow its rounding of anything else.
        check(worst <= 1e-6 * max(1.0, float(np.max(np.abs(want)))),
              f"voxels equal {source} (worst |Δ| {worst:.3g})")
    for name, m in (("sform", ours.get_sform()), ("qform", ours.get_qform())):
        d = float(np.max(np.abs(m - affine)))
        check(d < TOL_MM, f"{name} equals the {source} affine (worst |Δ| {d:.2e} mm)")
    # The same physical point for the same voxel, at the eight corners.
    corners = np.array([[i, j, k, 1] for i in (0, data.shape[0] - 1) for j in (0, data.shape[1] - 1)
                        for k in (0, data.shape[2] - 1)], dtype=float).T
    d = float(np.max(np.linalg.norm((ours.affine @ corners - affine @ corners)[:3], axis=0)))
    check(d < TOL_MM, f"corner voxels map to the same RAS points (worst {d:.2e} mm)")
    print(f"{failures} failures")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
