"""Voxel values of real DICOM files and of dcm2niix reference NIfTIs, by readers that share no
code with the crate (pydicom, nibabel), for tests/real_files.rs.

    python real_dicom_values.py dicom OUT FILE...   # one series: slices sorted along the normal
    python real_dicom_values.py nifti OUT REF.nii   # a dcm2niix reference, back in DICOM order

Writes OUT.f32 (little-endian float32, i fastest, then j, then k — the crate's Volume layout)
and OUT.json: {"dims": [i, j, k], "lps_from_index": 4x4 or null, ...}.

`dicom`: values after the modality LUT (RescaleSlope/Intercept); i = column, j = row,
k = slice; the affine from ImageOrientationPatient, ImagePositionPatient and PixelSpacing, the
slice step from the first to the second slice position (or the normal, 1 mm, for one slice).

`nifti`: the affine is the reference's, brought to this layout and to LPS. dcm2niix writes RAS with the DICOM rows reversed (j = rows − 1 − row), so its voxel
(x, J, k) is DICOM column x, row rows − 1 − J of slice k; this undoes that flip, giving
i = column, j = row, k = slice as for `dicom`.
"""

import json
import sys

import numpy as np


def dicom(out, files):
    import pydicom
    from pydicom.pixels import apply_modality_lut

    slices = []
    for f in files:
        ds = pydicom.dcmread(f)
        iop = np.array([float(x) for x in ds.ImageOrientationPatient])
        ipp = np.array([float(x) for x in ds.ImagePositionPatient])
        normal = np.cross(iop[:3], iop[3:])
        values = apply_modality_lut(ds.pixel_array, ds).astype(np.float64)
        slices.append((float(ipp @ normal), ipp, iop, ds, values))
    slices.sort(key=lambda s: s[0])
    _, ipp0, iop, ds0, _ = slices[0]
    row_mm, col_mm = (float(x) for x in ds0.PixelSpacing)
    normal = np.cross(iop[:3], iop[3:])
    step = slices[1][1] - ipp0 if len(slices) > 1 else normal
    m = np.eye(4)
    m[:3, 0] = iop[:3] * col_mm  # i = column: along the row direction, column spacing
    m[:3, 1] = iop[3:] * row_mm  # j = row: along the column direction, row spacing
    m[:3, 2] = step
    m[:3, 3] = ipp0
    vol = np.stack([s[4] for s in slices])  # (k, rows, cols): i fastest when flattened
    vol.astype("<f4").tofile(out + ".f32")
    info = {
        "dims": [int(vol.shape[2]), int(vol.shape[1]), int(vol.shape[0])],
        "lps_from_index": m.tolist(),
        "series_instance_uid": str(ds0.SeriesInstanceUID),
        "transfer_syntax_uid": str(ds0.file_meta.TransferSyntaxUID),
    }
    with open(out + ".json", "w") as fh:
        json.dump(info, fh)


def nifti(out, ref):
    import nibabel as nib

    img = nib.load(ref)
    a = np.asanyarray(img.dataobj).astype(np.float64)  # (x, J, k)
    a = a[:, ::-1, :]  # J → DICOM row
    vol = np.transpose(a, (2, 1, 0))  # (k, row, col)
    vol.astype("<f4").tofile(out + ".f32")
    # LPS from (i, j = rows − 1 − J, k): undo the row flip, then RAS → LPS.
    rows = a.shape[1]
    flip = np.eye(4)
    flip[1, 1] = -1.0
    flip[1, 3] = rows - 1
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine @ flip
    info = {
        "dims": [int(a.shape[0]), int(a.shape[1]), int(a.shape[2])],
        "lps_from_index": lps.tolist(),
    }
    with open(out + ".json", "w") as fh:
        json.dump(info, fh)


def nifti4d(ref):
    """The first volume of a 4-D reference: its voxel sum (in DICOM order, the sum does not
    depend on it) and its LPS affine in the crate's layout; printed as JSON."""
    import nibabel as nib

    img = nib.load(ref)
    a = np.asanyarray(img.dataobj[..., 0]).astype(np.float64)
    a = a * float(img.dataobj.slope) + float(img.dataobj.inter)
    rows = a.shape[1]
    flip = np.eye(4)
    flip[1, 1] = -1.0
    flip[1, 3] = rows - 1
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine @ flip
    print(json.dumps({"first_volume_sum": float(a.sum()), "lps_from_index": lps.tolist()}))


def main():
    if sys.argv[1] == "nifti4d":
        nifti4d(sys.argv[2])
        return
    kind, out, *files = sys.argv[1:]
    if kind == "dicom":
        dicom(out, files)
    elif kind == "nifti":
        nifti(out, files[0])
    else:
        sys.exit(f"unknown kind {kind!r}")


if __name__ == "__main__":
    main()
