"""Convert the ISETBio reference export (../shared/reference-data/isetbio) into data/.

Run once by a maintainer (``python tools/convert_isetbio_data.py``); the output in data/ is
committed, so nothing here runs at install or import time. Every table gets a header of ``# key:
value`` lines naming units, source, citation and licence; numbers are copied unchanged.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT.parent / "shared" / "reference-data" / "isetbio"
OUT = ROOT / "data"

ISETBIO = "ISETBio (github.com/isetbio/isetbio, commit 7e1e176f8c097bd113f1d866a57f22b04d4670f9)"
MIT = "ISETBio data, MIT License, Copyright (c) 2021 isetbio"
PTB = "Psychophysics Toolbox colorimetric data (derived from CVRL, Stockman & Sharpe), redistributed by ISETBio (MIT)"
THIBOS_LICENCE = (
    "Thibos virtual-eyes data, (c) 2002 Larry Thibos, Indiana University: 'Permission is "
    "granted to use this program for scientific research purposes. Commercial users should "
    "contact Indiana University for licensing arrangements.' RESEARCH USE ONLY, not MIT."
)


def write_table(path: Path, header: dict, columns: list[str], rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        for key, value in header.items():
            f.write(f"# {key}: {value}\n")
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([repr(float(x)) if not isinstance(x, str) else x for x in r])


def read_csv(path: Path):
    with path.open() as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def displays() -> None:
    for meta_path in sorted((SRC / "displays").glob("*.json")):
        name = meta_path.stem
        meta = json.loads(meta_path.read_text())
        cols, rows = read_csv(SRC / "displays" / f"{name}_spd.csv")
        gcols, grows = read_csv(SRC / "displays" / f"{name}_gamma.csv")
        n_prim = len(cols) - 2
        prim_names = [c.split("_")[0] for c in cols[1 : 1 + n_prim]]
        header = {
            "name": name,
            "isetbio_internal_name": meta.get("name"),
            "quantity": "spectral radiance of each primary at full drive, and ambient",
            "units": "wavelength_nm in nm; primaries and ambient in W/(sr m^2 nm)",
            "dpi": meta["dpi"],
            "viewing_distance_m": meta["viewing_distance_m"],
            "refresh_rate_hz": meta.get("refreshRate_Hz"),
            "primaries": " ".join(prim_names),
            "source": f"{ISETBIO} isettools/data/displays/{meta['file']}",
            "citation": "Farrell, Catrysse & Wandell (2012) Digital camera simulation, Appl. Opt. 51(4) A80, "
            "doi:10.1364/AO.51.000A80 (ISET display model)",
            "licence": MIT,
        }
        if name == "reflectance-display":
            header["note"] = (
                "ISETBio's theoretical reflectance-basis display; primaries can be negative at some wavelengths"
            )
        write_table(OUT / "displays" / f"{name}_spd.csv", header, ["wavelength_nm", *prim_names, "ambient"], rows)
        gheader = {
            "name": name,
            "quantity": "gamma table: DAC level k -> linear primary intensity in [0, 1]",
            "units": "dac_index (integer 0..N-1); intensities dimensionless",
            "source": f"{ISETBIO} isettools/data/displays/{meta['file']} (field gamma)",
            "licence": MIT,
        }
        write_table(
            OUT / "displays" / f"{name}_gamma.csv", gheader, ["dac_index", *prim_names], [[r[0], *r[2:]] for r in grows]
        )


def pigments() -> None:
    cols, rows = read_csv(SRC / "lens_density_ISETBio.csv")
    write_table(
        OUT / "pigments" / "lens_density_stockman1999.csv",
        {
            "quantity": "unit lens optical density (ISETBio Lens default density 1; transmittance = 10^-density)",
            "units": "wavelength_nm in nm; density dimensionless (log10)",
            "source": f"{ISETBIO} isettools/data/lens/lensDensity.mat (= PTB den_lens_ssf.mat)",
            "citation": "Stockman, Sharpe & Fach (1999) Vision Res. 39, 2901, doi:10.1016/S0042-6989(98)00225-9",
            "licence": PTB,
        },
        ["wavelength_nm", "density"],
        [r[:2] for r in rows],
    )
    cols, rows = read_csv(SRC / "macular_pigment_density.csv")
    write_table(
        OUT / "pigments" / "macular_density_bone1992.csv",
        {
            "quantity": "macular pigment optical density as tabulated (peak 0.3521); ISETBio divides by 0.3521 "
            "for unit peak density",
            "units": "wavelength_nm in nm; density dimensionless (log10)",
            "source": f"{ISETBIO} isettools/data/human/macularPigment.mat (= PTB den_mac_bone.mat)",
            "citation": "Bone, Landrum & Cains (1992) Vision Res. 32, 105, doi:10.1016/0042-6989(92)90118-3",
            "peak_density": "0.3521",
            "licence": PTB,
        },
        ["wavelength_nm", "density"],
        [r[:2] for r in rows],
    )
    cols, rows = read_csv(SRC / "cone_absorbance_StockmanSharpe.csv")
    write_table(
        OUT / "pigments" / "cone_log10_absorbance_stockman2000.csv",
        {
            "quantity": "log10 normalised photopigment absorbance spectra (peak 0) of L, M, S cones",
            "units": "wavelength_nm in nm; log10 absorbance dimensionless",
            "source": f"{ISETBIO} isettools/data/human/coneAbsorbance.mat (= PTB T_log10coneabsorbance_ss.mat)",
            "citation": "Stockman & Sharpe (2000) Vision Res. 40, 1711, doi:10.1016/S0042-6989(00)00021-3",
            "licence": PTB,
        },
        ["wavelength_nm", "L", "M", "S"],
        [r[:4] for r in rows],
    )


def cones_and_surfaces() -> None:
    cols, rows = read_csv(SRC / "cone_density_Curcio1990.csv")
    write_table(
        OUT / "cones" / "cone_density_curcio1990.csv",
        {
            "quantity": "cone density along the four principal retinal meridians",
            "units": "ecc_mm in mm on the retina; density in cones/mm^2",
            "source": "ISETBio HEAD data/datafiles/human/cones/coneDensityCurcio1990.mat",
            "citation": "Curcio, Sloan, Kalina & Hendrickson (1990) J. Comp. Neurol. 292, 497, "
            "doi:10.1002/cne.902920402",
            "licence": MIT,
        },
        ["meridian", "ecc_mm", "density_per_mm2"],
        rows,
    )
    cols, rows = read_csv(SRC / "macular_MPOD_vs_eccentricity_PutnamBland2014.csv")
    write_table(
        OUT / "cones" / "mpod_eccentricity_putnam2014.csv",
        {
            "quantity": "macular pigment optical density vs eccentricity",
            "units": "ecc_deg in degrees; MPOD dimensionless",
            "source": f"{ISETBIO} isettools/data/human/macularDensity.mat",
            "citation": "Putnam & Bland (2014) J. Biomed. Opt. 19, 096018 (ISETBio macular density data)",
            "licence": MIT,
        },
        ["ecc_deg", "mpod"],
        rows,
    )
    cols, rows = read_csv(SRC / "reflectance_basis_natural.csv")
    write_table(
        OUT / "surfaces" / "reflectance_basis_natural.csv",
        {
            "quantity": "linear-model basis functions of natural surface reflectances (first 8)",
            "units": "wavelength_nm in nm; basis functions dimensionless",
            "source": f"{ISETBIO} isettools/data/surfaces/reflectances/reflectanceBasis.mat",
            "citation": "Wandell (1995) Foundations of Vision, ch. 9; ISETBio reflectanceBasis",
            "licence": MIT,
        },
        cols,
        rows,
    )


def zernike() -> None:
    out = OUT / "zernike"
    for pupil in (30, 45, 60, 75):
        for kind in ("mean", "cov", "OD_subjects", "OS_subjects"):
            cols, rows = read_csv(SRC / "zernike" / f"thibos_IASstats{pupil}_{kind}.csv")
            write_table(
                out / f"thibos2002_pupil{pupil}_{kind.lower()}.csv",
                {
                    "quantity": {
                        "mean": "sample mean and s.d. of Zernike coefficients",
                        "cov": "covariance matrix of the Zernike coefficients",
                        "OD_subjects": "right-eye Zernike coefficients, one column per subject",
                        "OS_subjects": "left-eye Zernike coefficients, one column per subject",
                    }[kind],
                    "units": "OSA/ANSI single index j (0 = piston); coefficients in micrometres "
                    "(covariance in um^2); measured at 550 nm",
                    "pupil_diameter_mm": pupil / 10,
                    "source": f"{ISETBIO} external/thibosvirtualeyes/IASstats{pupil}.mat",
                    "citation": "Thibos, Hong, Bradley & Cheng (2002) J. Opt. Soc. Am. A 19, 2329, "
                    "doi:10.1364/JOSAA.19.002329; Thibos, Bradley & Hong (2002) virtual eyes",
                    "licence": THIBOS_LICENCE,
                },
                cols,
                rows,
            )
    with np.load(SRC / "zernike" / "jaeken_artal_2012.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(
        out / "jaeken_artal2012.npz",
        **arrays,
        header=np.array(
            "Jaeken & Artal (2012) IOVS 53, 3405, doi:10.1167/iovs.11-8993. zcoeffs_um[subject 130, eye 2 "
            "(right, left), horizontal_ecc 81 (-40..40 deg step 1), osa_j 15 (0..14)], micrometres, 4.0 mm pupil. "
            f"Source: ISETBio HEAD data/datafiles/human/wvf/zCoefsJaekenArtal2012.mat. Licence: {MIT}."
        ),
    )
    with np.load(SRC / "zernike" / "polans_2015_raw.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(
        out / "polans2015.npz",
        **arrays,
        header=np.array(
            "Polans, Jaeken, McNabb, Artal & Izatt (2015) Optica 2, 124, doi:10.1364/OPTICA.2.000124. "
            "data[subject 10, position 891, 20]: col 0 vertical ecc (deg), col 1 horizontal ecc (deg), "
            "cols 2..19 Zernike coefficients (um) for OSA j = 3..20; right eyes; 4.0 mm pupil. "
            f"Source: ISETBio HEAD data/datafiles/human/wvf/zCoefsPolans2015.mat. Licence: {MIT}."
        ),
    )


if __name__ == "__main__":
    displays()
    pigments()
    cones_and_surfaces()
    zernike()
    shutil.copy(SRC / "SOURCES.md", OUT / "ISETBIO_SOURCES.md")
    print("wrote", sum(1 for _ in OUT.rglob("*") if _.is_file()), "files under", OUT)
