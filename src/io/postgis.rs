//! `--zones PG:…`: the zones and touchdown points in PostGIS tables (GDAL's PostgreSQL
//! driver), for the services that answer "where is the nearest zone?" (`docs/SERVING.md`).
//!
//! The run writes its zones to a GeoPackage in the work directory as for `--zones x.gpkg`; at
//! publication this module copies them into the database **in one transaction**: a reader sees
//! the previous state of the tables or the new one, never a mix, and a failed or killed run
//! leaves them as they were (PostgreSQL rolls back a transaction whose client went away).
//! Only rows that changed are written: a zone's id is its first pixel (`engine::zones::zone_id`)
//! and each row carries a `content_key` (a hash of its geometry and attributes), so a zone that
//! is the same tonight as last night keeps its row; the others are deleted and inserted.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use gdal::spatial_ref::SpatialRef;
use gdal::vector::{
    sql::Dialect, Feature, FieldValue, LayerAccess, LayerOptions, OGRFieldType, OGRwkbGeometryType,
};
use gdal::{Dataset, DatasetOptions, GdalOpenFlags};

use super::vector::{TOUCHDOWN_LAYER, ZONES_LAYER};
use crate::error::{Error, Result};

/// What names a PostGIS target, as in every GDAL program.
pub const PG_PREFIX: &str = "PG:";

/// The table of the last run's parameters (`key`, `value`).
pub const METADATA_TABLE: &str = "landing_sites_metadata";

/// The column holding a zone row's content hash.
pub const CONTENT_KEY: &str = "content_key";

/// Whether `--zones` names a PostgreSQL connection (`PG:dbname=… host=…`).
pub fn is_postgis(target: &Path) -> bool {
    target.to_str().is_some_and(|s| s.starts_with(PG_PREFIX))
}

/// What a nightly update did to the tables.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PgUpdate {
    /// Zones whose rows were left as they were.
    pub kept: u64,
    /// Zone rows deleted (gone, or changed).
    pub deleted: u64,
    /// Zone rows inserted (new, or changed).
    pub inserted: u64,
}

/// The connection string without its password, for messages.
pub(crate) fn shown(conn: &str) -> String {
    conn.split_whitespace()
        .map(|kv| {
            if kv.to_ascii_lowercase().starts_with("password=") {
                "password=…"
            } else {
                kv
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Opens the database for update; a connection that fails, or a database without PostGIS, is
/// the user's to fix (exit 2).
pub fn open(conn: &str) -> Result<Dataset> {
    let ds = Dataset::open_ex(
        conn,
        DatasetOptions {
            open_flags: GdalOpenFlags::GDAL_OF_VECTOR | GdalOpenFlags::GDAL_OF_UPDATE,
            allowed_drivers: Some(&["PostgreSQL"]),
            ..Default::default()
        },
    )
    .map_err(|e| {
        Error::Input(format!(
            "--zones {}: cannot connect: {e}: {}",
            shown(conn),
            super::last_gdal_message()
        ))
    })?;
    if ds
        .execute_sql("SELECT postgis_version()", None, Dialect::DEFAULT)
        .is_err()
    {
        return Err(Error::Input(format!(
            "--zones {}: the database has no PostGIS; run CREATE EXTENSION postgis in it",
            shown(conn)
        )));
    }
    Ok(ds)
}

fn sql(ds: &Dataset, query: &str) -> Result<()> {
    ds.execute_sql(query, None, Dialect::DEFAULT)
        .map(|_| ())
        .map_err(|e| {
            Error::Runtime(format!(
                "PostGIS: {e}: {} (in: {})",
                super::last_gdal_message(),
                query.chars().take(120).collect::<String>()
            ))
        })
}

fn gdal_err(what: &str) -> impl FnOnce(gdal::errors::GdalError) -> Error + '_ {
    move |e| Error::gdal(format!("PostGIS: {what}"), e)
}

/// A zone feature's content hash: its geometry's WKB and every attribute, bit for bit.
fn content_key(f: &Feature<'_>, fields: usize) -> Result<String> {
    let mut h = match f.geometry() {
        Some(g) => super::fnv(0, &g.wkb().map_err(gdal_err("zone geometry"))?),
        None => super::fnv(0, b"-"),
    };
    for i in 0..fields {
        h = match f.field(i).map_err(gdal_err("zone field"))? {
            Some(FieldValue::RealValue(v)) => super::fnv(h, &v.to_bits().to_le_bytes()),
            Some(FieldValue::Integer64Value(v)) => super::fnv(h, &v.to_le_bytes()),
            Some(FieldValue::IntegerValue(v)) => super::fnv(h, &v.to_le_bytes()),
            Some(FieldValue::StringValue(s)) => super::fnv(h, s.as_bytes()),
            Some(other) => super::fnv(h, format!("{other:?}").as_bytes()),
            None => super::fnv(h, b"\0null"),
        };
    }
    Ok(format!("{h:016x}"))
}

fn id_of(f: &Feature<'_>, index: usize) -> Result<i64> {
    f.field_as_integer64(index)
        .map_err(gdal_err("zone id"))?
        .ok_or_else(|| Error::Internal("a zone without an id".into()))
}

/// The new zones' ids and content keys, from the staged GeoPackage.
fn staged_keys(src: &Dataset) -> Result<HashMap<i64, String>> {
    let mut layer = src
        .layer_by_name(ZONES_LAYER)
        .map_err(gdal_err("staged zones"))?;
    let fields = layer.defn().fields().count();
    let id = layer
        .defn()
        .field_index("id")
        .map_err(gdal_err("id field"))?;
    let mut keys = HashMap::new();
    for f in layer.features() {
        keys.insert(id_of(&f, id)?, content_key(&f, fields)?);
    }
    Ok(keys)
}

/// The tables' current ids and content keys (empty when the tables are new).
fn table_keys(pg: &Dataset) -> Result<HashMap<i64, String>> {
    let q = format!("SELECT id, {CONTENT_KEY} FROM {ZONES_LAYER}");
    let mut rows = pg
        .execute_sql(&q, None, Dialect::DEFAULT)
        .map_err(|e| {
            Error::Input(format!(
                "PostGIS: table {ZONES_LAYER} exists but was not written by landing-sites \
                 (no id or {CONTENT_KEY} column): {e}; drop it or write elsewhere \
                 (active_schema=… in the connection)"
            ))
        })?
        .ok_or_else(|| Error::Internal(format!("no result from {q}")))?;
    let mut keys = HashMap::new();
    for f in rows.features() {
        let key = f.field_as_string(1).map_err(gdal_err("content_key"))?;
        keys.insert(id_of(&f, 0)?, key.unwrap_or_default());
    }
    Ok(keys)
}

/// Creates the zones and touchdown tables like the staged layers (plus `content_key`), with
/// GiST indexes on their geometries.
fn create_tables(pg: &mut Dataset, src: &Dataset) -> Result<()> {
    for (name, ty, extra) in [
        (ZONES_LAYER, OGRwkbGeometryType::wkbMultiPolygon, true),
        (TOUCHDOWN_LAYER, OGRwkbGeometryType::wkbPoint, false),
    ] {
        let staged = src.layer_by_name(name).map_err(gdal_err("staged layer"))?;
        let srs: Option<SpatialRef> = staged.spatial_ref();
        let mut fields: Vec<(String, OGRFieldType::Type)> = staged
            .defn()
            .fields()
            .map(|f| (f.name(), f.field_type()))
            .collect();
        if extra {
            fields.push((CONTENT_KEY.to_string(), OGRFieldType::OFTString));
        }
        let layer = pg
            .create_layer(LayerOptions {
                name,
                srs: srs.as_ref(),
                ty,
                options: Some(&[
                    "GEOMETRY_NAME=geom",
                    "FID=fid",
                    "FID64=YES",
                    "SPATIAL_INDEX=GIST",
                    "OVERWRITE=NO",
                    "LAUNDER=NO",
                ]),
            })
            .map_err(gdal_err("creating a table"))?;
        let defs: Vec<(&str, OGRFieldType::Type)> =
            fields.iter().map(|(n, t)| (n.as_str(), *t)).collect();
        layer
            .create_defn_fields(&defs)
            .map_err(gdal_err("creating columns"))?;
    }
    Ok(())
}

/// Copies the staged features of `name` whose ids are in `ids` into the table of that name
/// (with their content key on zones).
fn insert(
    pg: &Dataset,
    src: &Dataset,
    name: &str,
    ids: &HashSet<i64>,
    keys: Option<&HashMap<i64, String>>,
) -> Result<u64> {
    let mut staged = src.layer_by_name(name).map_err(gdal_err("staged layer"))?;
    let table = pg.layer_by_name(name).map_err(gdal_err("table"))?;
    let names: Vec<String> = staged.defn().fields().map(|f| f.name()).collect();
    let id_index = staged.defn().field_index("id").map_err(gdal_err("id"))?;
    let mut targets = Vec::with_capacity(names.len());
    for n in &names {
        targets.push(table.defn().field_index(n).map_err(|e| {
            Error::Input(format!(
                "PostGIS: table {name} has no column {n} ({e}): it was made by another \
                 version of landing-sites; drop the tables to recreate them"
            ))
        })?);
    }
    let key_index = match keys {
        Some(_) => Some(
            table
                .defn()
                .field_index(CONTENT_KEY)
                .map_err(gdal_err(CONTENT_KEY))?,
        ),
        None => None,
    };
    let mut n = 0;
    for f in staged.features() {
        let id = id_of(&f, id_index)?;
        if !ids.contains(&id) {
            continue;
        }
        let mut out = Feature::new(table.defn()).map_err(gdal_err("feature"))?;
        if let Some(g) = f.geometry() {
            out.set_geometry(g.clone()).map_err(gdal_err("geometry"))?;
        }
        for (i, &t) in targets.iter().enumerate() {
            match f.field(i).map_err(gdal_err("field"))? {
                Some(v) => out.set_field(t, &v),
                None => out.set_field_null(t),
            }
            .map_err(gdal_err("field"))?;
        }
        if let (Some(k), Some(keys)) = (key_index, keys) {
            out.set_field_string(k, &keys[&id])
                .map_err(gdal_err(CONTENT_KEY))?;
        }
        out.create(&table).map_err(|e| {
            Error::Runtime(format!(
                "PostGIS: inserting into {name}: {e}: {}",
                super::last_gdal_message()
            ))
        })?;
        n += 1;
    }
    Ok(n)
}

fn quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// Replaces the tables' contents by the zones of the GeoPackage at `staged` (written by this
/// run), in one transaction, touching only rows that changed; `metadata` (the run's parameters)
/// replaces the metadata table's rows.
pub fn update(conn: &str, staged: &Path, metadata: &[(String, String)]) -> Result<PgUpdate> {
    let src = Dataset::open(staged).map_err(gdal_err("the staged zones"))?;
    let mut pg = open(conn)?;
    let fresh = pg.layer_by_name(ZONES_LAYER).is_err();
    let mut txn = pg
        .start_transaction()
        .map_err(gdal_err("starting a transaction"))?;
    if fresh {
        create_tables(&mut txn, &src)?;
    }
    // Also when only the metadata table was dropped.
    sql(
        &txn,
        &format!(
            "CREATE TABLE IF NOT EXISTS {METADATA_TABLE} (key text PRIMARY KEY, value text NOT NULL)"
        ),
    )?;
    let new = staged_keys(&src)?;
    let old = if fresh {
        HashMap::new()
    } else {
        table_keys(&txn)?
    };
    let gone: Vec<i64> = old
        .iter()
        .filter(|(id, k)| new.get(id) != Some(k))
        .map(|(id, _)| *id)
        .collect();
    let wanted: HashSet<i64> = new
        .iter()
        .filter(|(id, k)| old.get(id) != Some(k))
        .map(|(id, _)| *id)
        .collect();
    for chunk in gone.chunks(10_000) {
        let list = chunk
            .iter()
            .map(i64::to_string)
            .collect::<Vec<_>>()
            .join(",");
        for table in [ZONES_LAYER, TOUCHDOWN_LAYER] {
            sql(&txn, &format!("DELETE FROM {table} WHERE id IN ({list})"))?;
        }
    }
    let inserted = insert(&txn, &src, ZONES_LAYER, &wanted, Some(&new))?;
    insert(&txn, &src, TOUCHDOWN_LAYER, &wanted, None)?;
    for table in [ZONES_LAYER, TOUCHDOWN_LAYER] {
        sql(
            &txn,
            &format!("CREATE UNIQUE INDEX IF NOT EXISTS {table}_id_key ON {table} (id)"),
        )?;
    }
    sql(&txn, &format!("DELETE FROM {METADATA_TABLE}"))?;
    let mut rows: Vec<String> = metadata
        .iter()
        .map(|(k, v)| format!("({}, {})", quoted(k), quoted(v)))
        .collect();
    rows.push(format!("('ZONES', {})", quoted(&new.len().to_string())));
    rows.push(
        "('UPDATED_AT', to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'))"
            .into(),
    );
    sql(
        &txn,
        &format!(
            "INSERT INTO {METADATA_TABLE} (key, value) VALUES {}",
            rows.join(", ")
        ),
    )?;
    txn.commit().map_err(|e| {
        Error::Runtime(format!(
            "PostGIS: the commit failed, the tables are as they were: {e}: {}",
            super::last_gdal_message()
        ))
    })?;
    Ok(PgUpdate {
        kept: (new.len() - wanted.len()) as u64,
        deleted: gone.len() as u64,
        inserted,
    })
}
