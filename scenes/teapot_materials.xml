<!--
    Three Newell teapots (32 bicubic Bezier patches each): glass, gold, and a diffuse checkerboard
    applied through the patches' (u, v).

    Parameters: filename (the .bpt file, relative to this scene: by default the teapot shipped
    in the package, mi_bezier/data/teapot.bpt), spp, res_x, res_y, max_depth, e.g.
        mi-bezier render scenes/teapot_materials.xml -o teapot_materials.png -D spp=16 -D res_x=400 -D res_y=300
    The teapot's z axis is up; its patch normals point inward, hence flip_normals.
-->
<scene version="3.0.0">
    <default name="filename" value="../mi_bezier/data/teapot.bpt"/>
    <default name="spp" value="64"/>
    <default name="res_x" value="800"/>
    <default name="res_y" value="400"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="0, -26, 9" target="0, 0, 1.4" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res_x"/>
            <integer name="height" value="$res_y"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <!-- ==== Lights: a large soft key, a fill, and a faint ambient ==== -->

    <emitter type="constant">
        <rgb name="radiance" value="0.06, 0.065, 0.075"/>
    </emitter>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="8" y="8"/>
            <lookat origin="-14, -30, 22" target="0, 0, 1.2" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="11, 10.6, 10"/>
        </emitter>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <scale x="5" y="5"/>
            <lookat origin="24, -28, 8" target="0, 0, 1.2" up="0, 0, 1"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="3.5, 3.8, 4.2"/>
        </emitter>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0"/>
        </bsdf>
    </shape>

    <!-- ==== Studio sweep (a mi_bezier model) ==== -->

    <shape type="bezier">
        <string name="filename" value="models/backdrop.bpt"/>
        <transform name="to_world">
            <scale x="3.5" y="2" z="2.5"/>
            <translate y="7"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.3, 0.36, 0.44"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <!-- ==== The teapots ==== -->

    <shape type="bezier">
        <string name="filename" value="$filename"/>
        <boolean name="flip_normals" value="true"/>
        <transform name="to_world">
            <rotate z="1" angle="-20"/>
            <translate x="-6.5"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
        </bsdf>
    </shape>

    <shape type="bezier">
        <string name="filename" value="$filename"/>
        <boolean name="flip_normals" value="true"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>

    <shape type="bezier">
        <string name="filename" value="$filename"/>
        <boolean name="flip_normals" value="true"/>
        <transform name="to_world">
            <rotate z="1" angle="20"/>
            <translate x="6.5"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.85, 0.82, 0.75"/>
                <rgb name="color1" value="0.15, 0.25, 0.55"/>
                <transform name="to_uv">
                    <scale x="8" y="4"/>
                </transform>
            </texture>
        </bsdf>
    </shape>
</scene>
