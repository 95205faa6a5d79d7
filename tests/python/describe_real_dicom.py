"""Describe the real DICOM files under tests/data/dicom as pydicom sees them.

Writes one JSON object (to stdout, or to the path given with --out) keyed by each file's path
relative to the folder scanned. Per file: SOP class, modality, image type, size, frames,
transfer syntax, series, whether the plane geometry (ImagePositionPatient, PixelSpacing) is
there at the top level or in the functional groups, the Siemens MOSAIC tile count, and for
enhanced multi-frame objects a per-frame summary (DimensionIndexValues, FrameType, position,
rescale). Then the pixel data: which decoding plugins pydicom has for the transfer syntax,
which of them decoded it (or the error), and the decoded stored values (shape, dtype, min, max,
sum, md5 of the little-endian bytes) so another reader can be compared value for value.

Files without the DICM preamble (Philips DIRFILE, DICOMDIR) are listed with what they are.

    python describe_real_dicom.py tests/data/dicom --out tests/data/dicom/expected.json
"""

import argparse
import hashlib
import json
import os
import sys
from importlib import metadata

import numpy as np
import pydicom
from pydicom.pixels import get_decoder


def s(v):
    """JSON-able form of a pydicom value."""
    if v is None:
        return None
    if isinstance(v, pydicom.multival.MultiValue):
        return [s(x) for x in v]
    if isinstance(v, (pydicom.valuerep.DSfloat, float)):
        return float(v)
    if isinstance(v, (pydicom.valuerep.IS, int)):
        return int(v)
    return str(v)


def first_item(ds, keyword):
    seq = ds.get(keyword)
    return seq[0] if seq else None


def in_groups(ds, seq_kw, item_kw):
    """Where `item_kw` (inside `seq_kw`) is: shared, per-frame, or absent."""
    where = []
    shared = first_item(ds, "SharedFunctionalGroupsSequence")
    if shared is not None and first_item(shared, seq_kw) is not None:
        if item_kw in first_item(shared, seq_kw):
            where.append("shared")
    pf = ds.get("PerFrameFunctionalGroupsSequence")
    if pf:
        n = sum(
            1
            for f in pf
            if first_item(f, seq_kw) is not None and item_kw in first_item(f, seq_kw)
        )
        if n:
            where.append(f"per-frame ({n} of {len(pf)})")
    return where


def frame_summary(ds):
    """Per-frame DimensionIndexValues, FrameType, position and rescale of an enhanced object."""
    pf = ds.get("PerFrameFunctionalGroupsSequence")
    if not pf:
        return None
    shared = first_item(ds, "SharedFunctionalGroupsSequence")

    def pick(frame, seq_kw, item_kw):
        for src in (frame, shared):
            if src is None:
                continue
            it = first_item(src, seq_kw)
            if it is not None and item_kw in it:
                return s(it.get(item_kw))
        return None

    frames = []
    for f in pf:
        ftype = None
        for kw in ("MRImageFrameTypeSequence", "CTImageFrameTypeSequence", "FrameTypeSequence"):
            it = first_item(f, kw)
            if it is not None and "FrameType" in it:
                ftype = s(it.FrameType)
                break
        frames.append(
            {
                "dimension_index_values": pick(f, "FrameContentSequence", "DimensionIndexValues"),
                "frame_type": ftype,
                "stack_id": pick(f, "FrameContentSequence", "StackID"),
                "in_stack_position": pick(f, "FrameContentSequence", "InStackPositionNumber"),
                "temporal_position_index": pick(f, "FrameContentSequence", "TemporalPositionIndex"),
                "image_position_patient": pick(f, "PlanePositionSequence", "ImagePositionPatient"),
                "rescale": [
                    pick(f, "PixelValueTransformationSequence", "RescaleSlope"),
                    pick(f, "PixelValueTransformationSequence", "RescaleIntercept"),
                    pick(f, "PixelValueTransformationSequence", "RescaleType"),
                ],
            }
        )
    counts = {}
    for fr in frames:
        key = "\\".join(fr["frame_type"] or ["(none)"])
        counts[key] = counts.get(key, 0) + 1
    dims = []
    for item in ds.get("DimensionIndexSequence", []):
        dims.append(
            {
                "pointer": str(item.get("DimensionIndexPointer")),
                "label": s(item.get("DimensionDescriptionLabel")),
                "functional_group": str(item.get("FunctionalGroupPointer")),
            }
        )
    positions = {tuple(fr["image_position_patient"] or []) for fr in frames}
    return {
        "dimension_index": dims,
        "frame_type_counts": counts,
        "distinct_positions": len(positions),
        "distinct_rescales": len({tuple(map(str, fr["rescale"])) for fr in frames}),
        "frames": frames,
    }


def plugins_for(ts):
    try:
        dec = get_decoder(ts)
    except Exception:
        return [], []
    return sorted(dec.available_plugins), sorted(dec.missing_dependencies)


def decode(ds, ts):
    """Try each available plugin; stats of the first success."""
    available, missing = plugins_for(ts)
    tried = {}
    stats = None
    for plugin in available or [""]:
        try:
            ds.pixel_array_options(decoding_plugin=plugin)
            ds._pixel_array = None  # decode again with this plugin
            arr = ds.pixel_array
            tried[plugin or "default"] = "ok"
            if stats is None:
                a = np.ascontiguousarray(arr)
                le = a.astype(a.dtype.newbyteorder("<"), copy=False)
                stats = {
                    "plugin": plugin or "default",
                    "shape": list(a.shape),
                    "dtype": str(a.dtype),
                    "min": a.min().item(),
                    "max": a.max().item(),
                    "sum": int(a.astype(np.int64).sum()) if a.dtype.kind in "iu" else float(a.sum()),
                    "md5_le": hashlib.md5(le.tobytes()).hexdigest(),
                }
        except Exception as e:  # noqa: BLE001 — the message is the finding
            tried[plugin or "default"] = f"{type(e).__name__}: {e}".splitlines()[0][:300]
    return {
        "plugins_available": available,
        "plugins_missing_dependencies": missing,
        "tried": tried,
        "decoded": stats,
    }


def describe(path):
    try:
        ds = pydicom.dcmread(path)
    except pydicom.errors.InvalidDicomError:
        ds = pydicom.dcmread(path, force=True, stop_before_pixels=True)
        msc = ds.file_meta.get("MediaStorageSOPClassUID") if "file_meta" in dir(ds) else None
        return {
            "dicm_preamble": False,
            "media_storage_sop_class": s(msc),
            "media_storage_sop_class_name": msc.name if msc else None,
            "note": "no DICM preamble: not a Part 10 image file",
        }
    meta = ds.file_meta
    ts = meta.TransferSyntaxUID
    sop = ds.get("SOPClassUID") or meta.get("MediaStorageSOPClassUID")
    out = {
        "dicm_preamble": True,
        "sop_class_uid": s(sop),
        "sop_class_name": sop.name if sop else None,
        "modality": s(ds.get("Modality")),
        "image_type": s(ds.get("ImageType")),
        "series_instance_uid": s(ds.get("SeriesInstanceUID")),
        "series_number": s(ds.get("SeriesNumber")),
        "series_description": s(ds.get("SeriesDescription")),
        "instance_number": s(ds.get("InstanceNumber")),
        "rows": s(ds.get("Rows")),
        "columns": s(ds.get("Columns")),
        "number_of_frames": s(ds.get("NumberOfFrames")),
        "samples_per_pixel": s(ds.get("SamplesPerPixel")),
        "photometric_interpretation": s(ds.get("PhotometricInterpretation")),
        "bits_allocated": s(ds.get("BitsAllocated")),
        "bits_stored": s(ds.get("BitsStored")),
        "pixel_representation": s(ds.get("PixelRepresentation")),
        "rescale": [s(ds.get("RescaleSlope")), s(ds.get("RescaleIntercept"))],
        "transfer_syntax_uid": str(ts),
        "transfer_syntax_name": ts.name,
        "has_image_position_patient": "ImagePositionPatient" in ds,
        "has_image_orientation_patient": "ImageOrientationPatient" in ds,
        "has_pixel_spacing": "PixelSpacing" in ds,
        "image_position_patient": s(ds.get("ImagePositionPatient")),
        "image_orientation_patient": s(ds.get("ImageOrientationPatient")),
        "pixel_spacing": s(ds.get("PixelSpacing")),
        "slice_thickness": s(ds.get("SliceThickness")),
        "gantry_detector_tilt": s(ds.get("GantryDetectorTilt")),
        "has_pixel_data": "PixelData" in ds,
    }
    if "PerFrameFunctionalGroupsSequence" in ds:
        out["functional_groups"] = {
            "image_position_patient": in_groups(ds, "PlanePositionSequence", "ImagePositionPatient"),
            "image_orientation_patient": in_groups(
                ds, "PlaneOrientationSequence", "ImageOrientationPatient"
            ),
            "pixel_spacing": in_groups(ds, "PixelMeasuresSequence", "PixelSpacing"),
        }
        out["enhanced"] = frame_summary(ds)
    mosaic = ds.get((0x0019, 0x100A))
    if mosaic is not None:
        v = mosaic.value
        if isinstance(v, bytes):
            v = int.from_bytes(v[:2], "little")
        out["siemens_number_of_images_in_mosaic"] = s(v)
    if "ContentSequence" in ds:
        out["structured_report"] = True
    if "PixelData" in ds:
        out["pixels"] = decode(ds, ts)
    return out


def versions():
    v = {"python": sys.version.split()[0]}
    for pkg in ("pydicom", "numpy", "pylibjpeg", "pylibjpeg-libjpeg", "pylibjpeg-openjpeg",
                "pylibjpeg-rle", "pyjpegls", "python-gdcm"):
        try:
            v[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            v[pkg] = None
    return v


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--out")
    a = ap.parse_args()
    files = {}
    for d, dirs, fs in os.walk(a.root):
        dirs.sort()
        for f in sorted(fs):
            p = os.path.join(d, f)
            rel = os.path.relpath(p, a.root)
            if rel == "expected.json" or f.endswith((".nii", ".json", ".txt", ".md")):
                continue
            files[rel] = describe(p)
    doc = {
        "generated_by": "tests/python/describe_real_dicom.py",
        "environment": versions(),
        "files": files,
    }
    text = json.dumps(doc, indent=1, sort_keys=False) + "\n"
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
